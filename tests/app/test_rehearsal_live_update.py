"""The live-update rehearsal of issue 27, short: a map update uploaded through the admin API while
clients query a default ``lamp serve`` (one worker per core): every query 200, the upload acknowledged
with the next version, every worker on it within the allowance, no answer from the old version once
every worker serves the new one, and the listings name it. The full run with committed results is
``benchmarks/rehearse_live_update.py``."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from tests.app.serving import free_port

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))

import rehearse_live_update  # noqa: E402


@pytest.mark.slow
def test_an_update_under_load_swaps_without_errors_or_stale_answers(tiny_cache, tmp_path):
    args = rehearse_live_update.parse_args(
        ["--clients", "4", "--before", "2", "--after", "3", "--min-steps", "20", "--epochs", "1",
         "--listing-tries", "6", "--port", str(free_port()), "--demo-cache", str(tiny_cache / "demo"),
         "--scenario-cache", str(tmp_path / "scenarios")])
    res = rehearse_live_update.run(args)
    assert res["queries"]["during_update"]["total"] > 0, res["queries"]  # the load ran through the update
    assert res["upload"]["status"] == 200 and res["upload"]["version"] == res["upload"]["version_before"] + 1, res["upload"]
    assert res["checks"] == {k: True for k in res["checks"]}, (res["checks"], res["swap"], res["queries"])
    assert res["passed"]

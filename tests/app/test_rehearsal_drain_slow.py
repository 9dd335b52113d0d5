"""Rehearsals 3 and 4 of issue 26, short: SIGTERM during a burst (in-flight queries finish, new
ones get 503 SHUTTING_DOWN until the port closes, no other 5xx, exit within the grace period) and
slow clients trickling headers beside normal ones (every normal query answered). The full runs
with committed results are ``benchmarks/rehearse_drain.py`` and ``rehearse_slow_clients.py``."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from tests.app.serving import free_port

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))

import rehearse_drain  # noqa: E402
import rehearse_slow_clients  # noqa: E402


@pytest.mark.slow
def test_sigterm_during_a_burst_drains(tiny_cache):
    args = rehearse_drain.parse_args(["--clients", "4", "--before", "2", "--port", str(free_port()),
                                      "--demo-cache", str(tiny_cache / "demo")])
    res = rehearse_drain.run(args)
    # in flight as the client sees it: a request still on its way when SIGTERM lands is new to the server
    assert "200" in res["in_flight_at_sigterm"] and set(res["in_flight_at_sigterm"]) <= {"200", "503 SHUTTING_DOWN"}, res
    assert res["other_5xx"] == 0, res["other_5xx_labels"]
    assert res["passed"], res
    after = res["sent_after_sigterm"]
    assert after.get("503 SHUTTING_DOWN", 0) > 0 and res["drain_503_retry_after"] == ["1"], res
    assert set(after) <= {"200", "503 SHUTTING_DOWN", "ConnectionRefusedError", "ConnectionResetError",
                          "RemoteDisconnected", "BrokenPipeError"}, res
    assert res["exit_after_sigterm_s"] < rehearse_drain.GRACE_PERIOD_S


@pytest.mark.slow
def test_slow_clients_do_not_starve_normal_ones(tiny_cache):
    args = rehearse_slow_clients.parse_args(["--clients", "2", "--slow", "40", "--seconds", "4", "--port",
                                             str(free_port()), "--demo-cache", str(tiny_cache / "demo")])
    res = rehearse_slow_clients.run(args)
    for kind in ("keep_alive", "new_connection"):
        during = res[kind]["slow"]
        assert during["total"] > 0 and during["by_status"] == {"200": during["total"]}, res
    assert res["slow"]["opened"] == 40 and res["slow"]["still_open_at_end"] == 40, res  # held, not answered
    assert res["process_alive"]

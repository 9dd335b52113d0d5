"""Rehearsal 1 of issue 26, short: two replica processes on their own PostgreSQL, the server
stopped for 4 s under load. Queries keep answering (no 500), writes get 503
``DATABASE_UNAVAILABLE`` with ``Retry-After``, both replicas recover without a restart and no
version is lost or torn. The full 10 s run is ``benchmarks/rehearse_pg_restart.py``."""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))

import rehearse_pg_restart  # noqa: E402

pytestmark = [pytest.mark.postgres, pytest.mark.slow]


def test_postgres_stopped_under_load(tiny_cache, tmp_path):
    if shutil.which("pg_ctl") is None and not list(Path("/usr/lib/postgresql").glob("*/bin/pg_ctl")):
        pytest.skip("no PostgreSQL binaries (the Debian package postgresql)")
    args = argparse.Namespace(label="test", before=4.0, outage=4.0, after=6.0, clients=2, write_pause=0.3,
                              sync_interval=1.0, ready_timeout=300.0, recover_timeout=60.0,
                              demo_cache=tiny_cache / "demo", keep_logs=None, code=None)
    res = rehearse_pg_restart.run(args)
    q, w = res["queries"], res["writes"]
    assert q["during"]["total"] > 0 and q["non_200"] == 0, q
    assert w["during"]["total"] > 0, w
    during = w["during"]
    assert set(during["by_status"]) <= {"200", "503"}, during  # 200: sent just before the server was back
    assert during["codes"] and set(during["codes"]) == {"DATABASE_UNAVAILABLE"}, during
    assert during["503_with_retry_after"] == during["by_status"].get("503", 0) > 0
    assert all(q["monotonic"].values()), q["monotonic"]
    assert res["final_replace"]["status"] == 200 and set(res["final_replace"]["served_after_s"]) == {"a", "b"}
    assert all(res["replicas_alive_without_restart"].values())
    assert res["consistency"]["ok"], res["consistency"]

"""Two replica processes (``python -m app serve``) on one live PostgreSQL: a swap through A
reaches B within the bound with no failing query, and a replica killed mid-import leaves
the other serving the old version and the database without a half-imported map."""

from __future__ import annotations

import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
from sqlalchemy import text

from app.db import make_engine
from app.replicas import Replica

pytestmark = [pytest.mark.postgres, pytest.mark.slow]

SITE, LEVEL = "sim-tiny", "L1"
SYNC_INTERVAL_S = 2.0
LOAD_ALLOWANCE_S = 10.0
"""Time to write out and load a tiny bundle on a busy 2-core machine (measured ~1 s idle)."""


@pytest.fixture
def pair(pg_url, tmp_path, seed_demo, admin_key):
    """Replicas A and B started together on an empty database, both configured with the tiny
    demo: one imports it, the other waits for it and loads it from the database."""
    env = {"LAMP_DEMO_PRESET": "tiny", "LAMP_ADMIN_KEYS": admin_key, "LAMP_SYNC_INTERVAL_S": str(SYNC_INTERVAL_S)}
    reps = [Replica(n, seed_demo(tmp_path / n), pg_url, env=dict(env)).start() for n in ("a", "b")]
    try:
        with ThreadPoolExecutor(2) as pool:
            list(pool.map(lambda r: r.wait_ready(400), reps))
        yield reps
    finally:
        for r in reps:
            r.stop()


def _example(rep: Replica) -> dict:
    return json.loads((rep.data_dir / "demo" / "tiny-seed0" / "demo.json").read_text())["example"]


def _variant(rep: Replica, name: str, clone) -> str:
    """A copy of the served bundle, in ``rep``'s data dir, whose bundle.json differs."""
    src = rep.data_dir / "demo" / "tiny-seed0" / "bundles" / LEVEL
    return str(clone(src, rep.data_dir / "in" / name, meta={"map_id": f"{name:0>32}"[:32], "note": name}))


class Hammer:
    """Sequential queries on one replica until stopped: ``(time, status, map_version)``."""

    def __init__(self, rep: Replica, body: dict) -> None:
        self.rep, self.body, self.seen = rep, body, []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                status, d = self.rep.post("/v1/query", self.body, timeout=30)
                self.seen.append((time.monotonic(), status, d.get("map_version") if isinstance(d, dict) else None))
            except OSError as e:
                self.seen.append((time.monotonic(), repr(e), None))

    def __enter__(self) -> "Hammer":
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join(60)

    def first(self, version: int) -> float | None:
        return next((t for t, s, v in self.seen if v == version), None)


def _assert_clean(hammer: Hammer) -> None:
    bad = [x for x in hammer.seen if x[1] != 200]
    assert not bad, bad[:3]
    versions = [v for _, _, v in hammer.seen]
    assert versions == sorted(versions), "a replica answered with an older version than it had served"


def test_swap_through_a_reaches_b_within_the_bound(pair, admin_key, clone):
    a, b = pair
    for r in pair:
        ready = r.get("/readyz")[1]
        assert [(m["site_id"], m["version"]) for m in ready["maps"]] == [(SITE, 1)], ready
    assert b.get("/healthz")[1]["sync"]["listening"] is True
    path = _variant(a, "v2", clone)
    with Hammer(b, _example(a)) as hb, Hammer(a, _example(a)) as ha:
        time.sleep(1.5)
        t_put = time.monotonic()
        status, body = a.put(f"/v1/admin/maps/{SITE}/{LEVEL}", {"path": path},
                             headers={"Authorization": f"Bearer {admin_key}"}, timeout=120)
        t_done = time.monotonic()
        assert status == 200 and body["version"] == 2, body
        deadline = t_done + SYNC_INTERVAL_S + LOAD_ALLOWANCE_S
        while hb.first(2) is None and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
    _assert_clean(hb)
    _assert_clean(ha)
    t_b = hb.first(2)
    assert t_b is not None, f"B did not serve v2 within {SYNC_INTERVAL_S + LOAD_ALLOWANCE_S:.0f} s of the swap"
    print(f"PUT took {t_done - t_put:.2f} s; B served v2 {t_b - t_done:.2f} s after it returned; "
          f"B answered {len(hb.seen)} queries, A {len(ha.seen)}")
    assert b.get("/readyz")[1]["maps"][0]["version"] == 2


def test_replica_killed_mid_import_leaves_old_version_and_no_half_map(pair, pg_url, admin_key, clone):
    a, b = pair
    eng = make_engine(pg_url)
    with eng.connect() as c:
        before = c.execute(text("SELECT version, sha256 FROM map_heads")).one()
        blobs_before = set(c.execute(text("SELECT sha256 FROM blobs")).scalars())
    path = _variant(a, "doomed", clone)
    auth = {"Authorization": f"Bearer {admin_key}"}
    put_result: list = []

    def put() -> None:
        try:
            put_result.append(a.put(f"/v1/admin/maps/{SITE}/{LEVEL}", {"path": path}, headers=auth, timeout=120))
        except OSError as e:  # the replica dies under the request
            put_result.append(e)

    # A's import transaction has written blobs (uncommitted) when it holds a row lock on them.
    writing = text("SELECT count(*) FROM pg_locks l JOIN pg_stat_activity s ON s.pid = l.pid "
                   "WHERE l.relation = 'blobs'::regclass AND l.mode = 'RowExclusiveLock' "
                   "AND s.datname = current_database()")
    with Hammer(b, _example(a)) as hb:
        t = threading.Thread(target=put)
        t.start()
        caught = False
        with eng.connect() as c:
            t0 = time.monotonic()
            while time.monotonic() - t0 < 120 and not put_result:
                if c.execute(writing).scalar():
                    a.kill()
                    caught = True
                    break
                c.rollback()
                time.sleep(0.005)
        t.join(60)
        assert caught and not (put_result and isinstance(put_result[0], tuple)), \
            f"the import finished before it could be killed: {put_result}"
        time.sleep(SYNC_INTERVAL_S + 1)  # B polls meanwhile: nothing new to see
    _assert_clean(hb)
    assert {v for _, _, v in hb.seen} == {1} and len(hb.seen) > 3

    with eng.connect() as c:
        t0 = time.monotonic()  # the server notices the dead client and rolls back
        while c.execute(writing).scalar() and time.monotonic() - t0 < 30:
            c.rollback()
            time.sleep(0.1)
        assert c.execute(text("SELECT version, sha256 FROM map_heads")).one() == before
        assert c.execute(text("SELECT version FROM levels")).scalars().all() == [1]
        assert set(c.execute(text("SELECT sha256 FROM blobs")).scalars()) == blobs_before
        assert c.execute(text("SELECT count(*) FROM blobs WHERE sha256 NOT IN "
                              "(SELECT sha256 FROM level_files)")).scalar() == 0
    eng.dispose()
    assert b.get("/readyz")[1]["maps"][0]["version"] == 1
    # Nothing is left locked: the next import (through B) gets version 2.
    status, body = b.put(f"/v1/admin/maps/{SITE}/{LEVEL}", {"path": _variant(b, "next", clone)}, headers=auth,
                         timeout=120)
    assert status == 200 and body["version"] == 2, body

"""The service on a live PostgreSQL (``LAMP_TEST_DATABASE_URL``; each test gets a fresh
database): migrations, the admin cycle, pagination, concurrency, and several replicas (apps
in this process, each with its own data dir) sharing maps through the database."""

from __future__ import annotations

import hashlib
import json
import shutil
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from sqlalchemy import inspect, select, text

from app.db import make_engine, make_session_factory, run_migrations
from app.models import Base, Blob, Level, LevelFile, MapHead, Site

pytestmark = pytest.mark.postgres

SITE, LEVEL = "sim-tiny", "L1"


@pytest.fixture
def replica(tmp_path, pg_url, app_client, seed_demo, admin_key):
    """``replica(name, demo=False, **settings) -> TestClient``: an app on this test's database
    with its own data dir (``demo``: seeded with the tiny demo, which it imports if the
    database has no map)."""

    def make(name: str, demo: bool = False, **kw):
        from app.settings import load_settings

        data = tmp_path / name
        if demo:
            seed_demo(data)
        kw.setdefault("demo_preset", "tiny" if demo else "none")
        kw.setdefault("sync_interval_s", 0.5)
        return app_client(load_settings(data_dir=data, database_url=pg_url, viewer=False, admin_keys=admin_key,
                                        torch_threads=0, **kw))

    return make


def _close(*clients) -> None:
    for c in clients:
        c.__exit__(None, None, None)


def _wait_version(client, version: int | None, timeout: float = 20.0) -> float:
    """Seconds until ``client`` serves ``version`` of sim-tiny/L1 (None: serves nothing)."""
    reg = client.app.state.services.registry
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        e = reg.peek(SITE, LEVEL)
        if (e.version if e else None) == version:
            return time.monotonic() - t0
        time.sleep(0.02)
    e = reg.peek(SITE, LEVEL)
    raise AssertionError(f"still at {e.version if e else None}, wanted {version} after {timeout} s")


def _variant(src: Path, dst: Path, note: str, clone) -> Path:
    """A copy of the tiny bundle whose bundle.json differs (a new map digest and map_id)."""
    return clone(src, dst, meta={"map_id": hashlib.sha256(note.encode()).hexdigest()[:32], "note": note})


def _put(client, path: Path, auth) -> dict:
    r = client.put(f"/v1/admin/maps/{SITE}/{LEVEL}", json={"path": str(path)}, headers=auth)
    assert r.status_code in (200, 201), r.text
    return r.json()


def _db_state(url: str) -> dict:
    eng = make_engine(url)
    try:
        with make_session_factory(eng)() as s:
            return {
                "levels": s.execute(select(Site.site_id, Level.level_name, Level.version, Level.sha256)
                                    .join(Level.site)).all(),
                "heads": s.execute(select(MapHead.site_id, MapHead.level_name, MapHead.version,
                                          MapHead.sha256)).all(),
                "blobs": set(s.scalars(select(Blob.sha256))),
                "referenced": set(s.scalars(select(LevelFile.sha256))),
            }
    finally:
        eng.dispose()


# ---------------------------------------------------------------------- migrations
def test_migrations_from_empty(pg_url):
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext
    from alembic.script import ScriptDirectory

    from app.db import alembic_config

    eng = make_engine(pg_url)
    run_migrations(eng)
    assert {"sites", "levels", "nodes", "edges", "blobs", "level_files", "map_heads",
            "alembic_version"} <= set(inspect(eng).get_table_names())
    heads = ScriptDirectory.from_config(alembic_config()).get_heads()
    assert len(heads) == 1
    with eng.connect() as c:
        assert c.execute(text("SELECT version_num FROM alembic_version")).scalar() == heads[0]
        assert c.execute(text("SELECT data_type FROM information_schema.columns WHERE table_name = 'blobs' "
                              "AND column_name = 'data'")).scalar() == "bytea"
        diff = compare_metadata(MigrationContext.configure(c), Base.metadata)
    assert diff == [], f"models and migrations differ on PostgreSQL: {diff}"
    run_migrations(eng)  # idempotent
    eng.dispose()


def test_upgrade_from_previous_revision_shares_existing_maps(replica, pg_url, tiny_bundle, tmp_path):
    """A database at 0001 (levels that name a bundle directory) is upgraded: the files move
    into blobs, heads are set, and a replica that never saw the directory serves the map."""
    eng = make_engine(pg_url)
    run_migrations(eng, "0001_initial")
    local = tmp_path / "old-replica" / "maps" / SITE / LEVEL / "v3"
    shutil.copytree(tiny_bundle, local)
    meta = json.loads((local / "bundle.json").read_text())
    from lamp_core.bundle import bundle_digest

    with eng.begin() as c:
        site_pk = c.execute(text("INSERT INTO sites (site_id, created_at) VALUES (:s, now()) RETURNING id"),
                            {"s": SITE}).scalar()
        c.execute(text("INSERT INTO levels (site_pk, level_name, elevation, bundle_path, sha256, encoder_id, "
                       "dimension, version, map_id, created_at, updated_at, simulated, node_count, edge_count, "
                       "bounds) VALUES (:p, :l, 0, :path, :sha, :enc, :d, 3, :mid, now(), now(), true, 0, 0, "
                       "'{}')"),
                  {"p": site_pk, "l": LEVEL, "path": str(local), "sha": bundle_digest(meta),
                   "enc": meta["encoder"], "d": meta["embedding_dim"], "mid": meta["map_id"]})
        # a second level whose directory is gone: upgraded, not shared, reported on load
        c.execute(text("INSERT INTO levels (site_pk, level_name, elevation, bundle_path, sha256, encoder_id, "
                       "dimension, version, map_id, created_at, updated_at, simulated, node_count, edge_count, "
                       "bounds) VALUES (:p, 'L9', 0, '/nonexistent', :sha, 'e', 3, 1, '', now(), now(), "
                       "true, 0, 0, '{}')"), {"p": site_pk, "sha": "0" * 64})
    run_migrations(eng)
    state = _db_state(pg_url)
    assert sorted(state["heads"]) == [(SITE, LEVEL, 3, bundle_digest(meta)), (SITE, "L9", 1, "0" * 64)]
    assert state["blobs"] == state["referenced"] and len(state["blobs"]) == 1 + len(meta["files"])
    # Down one revision and up again.
    from alembic import command

    from app.db import alembic_config

    cfg = alembic_config()
    with eng.begin() as conn:
        cfg.attributes["connection"] = conn
        command.downgrade(cfg, "0001_initial")
    assert "blobs" not in inspect(eng).get_table_names()
    run_migrations(eng)
    assert _db_state(pg_url)["blobs"] == state["blobs"]
    eng.dispose()

    shutil.rmtree(local)  # the new replica has no copy anywhere: only the database
    c = replica("new-replica")
    try:
        ready = c.get("/readyz").json()
        assert [m["version"] for m in ready["maps"] if m["level_name"] == LEVEL] == [3]
        assert len(ready["load_failures"]) == 1 and "sim-tiny/L9" in ready["load_failures"][0]
        q = c.app.state.services.registry.peek(SITE, LEVEL)
        assert q.bundle_path.is_relative_to(tmp_path / "new-replica")
    finally:
        _close(c)


# ---------------------------------------------------------------------- one replica
def test_import_replace_delete(replica, pg_url, tiny_bundle, tmp_path, clone, auth, problem):
    c = replica("a", demo=True)
    try:
        data = c.app.state.services.settings.resolved_data_dir
        first = _db_state(pg_url)
        assert [(s, lv, v) for s, lv, v, _ in first["levels"]] == [(SITE, LEVEL, 1)]
        assert first["blobs"] == first["referenced"] and first["blobs"]
        lab = clone(tiny_bundle, data / "in" / "lab", meta={"site": "lab"})
        r = c.post("/v1/admin/maps", json={"path": str(lab)}, headers=auth)
        assert r.status_code == 201 and r.json()["version"] == 1, r.text
        problem(c.post("/v1/admin/maps", json={"path": str(lab)}, headers=auth), 409, "MAP_EXISTS")
        v2 = _put(c, _variant(tiny_bundle, data / "in" / "v2", "second", clone), auth)
        assert v2["version"] == 2
        state = _db_state(pg_url)
        # Identical files are stored once (content-addressed): only the new bundle.json is added,
        # and the replaced bundle.json is gone.
        assert len(state["blobs"]) == len(first["blobs"]) + 2 - 1
        assert state["blobs"] == state["referenced"]
        body = {"site_id": SITE, "goal": {"text": "a bench"}, "start": {"level_name": LEVEL, "position":
                {"x": 20.0, "y": 8.0, "z": 1.2}, "yaw": 0.0}}
        assert c.post("/v1/query", json=body).json()["map_version"] == 2
        # Listings read the database: sites, one site's levels, the admin list and one map.
        assert {x["site_id"] for x in c.get("/v1/sites").json()["data"]} == {SITE, "lab"}
        assert c.get(f"/v1/sites/{SITE}").json()["levels"][0]["bundle_version"] == 2
        listed = c.get("/v1/admin/maps", headers=auth).json()
        assert listed["count"] == 2 and all(m["loaded"] for m in listed["data"])
        assert c.get(f"/v1/admin/maps/{SITE}/{LEVEL}", headers=auth).json()["version"] == 2
        problem(c.get("/v1/admin/maps/lab/L7", headers=auth), 404, "UNKNOWN_MAP")
        assert c.delete(f"/v1/admin/maps/{SITE}/{LEVEL}", headers=auth).status_code == 204
        problem(c.post("/v1/query", json=body), 404, "UNKNOWN_SITE")
        heads = {(s, lv): (v, d) for s, lv, v, d in _db_state(pg_url)["heads"]}
        assert heads[(SITE, LEVEL)] == (2, None)  # tombstone: versions never repeat
        # Re-created after the delete: the version continues from the tombstone.
        assert _put(c, clone(tiny_bundle, data / "in" / "again"), auth)["version"] == 3
        assert c.post("/v1/query", json=body).json()["map_version"] == 3
        end = _db_state(pg_url)
        assert end["blobs"] == end["referenced"]
    finally:
        _close(c)


def test_pagination(replica, pg_url, tmp_path, problem):
    c = replica("a", demo=True)
    try:
        base = f"/v1/sites/{SITE}/levels/{LEVEL}"
        for kind in ("nodes", "edges"):
            full = c.get(f"{base}/{kind}").json()
            assert full["count"] == len(full["data"]) > 10
            pages, offset = [], 0
            while offset < full["count"]:
                page = c.get(f"{base}/{kind}", params={"offset": offset, "limit": 7}).json()
                assert page["count"] == full["count"] and page["offset"] == offset and page["limit"] == 7
                assert 0 < len(page["data"]) <= 7
                pages += page["data"]
                offset += 7
            assert pages == full["data"]  # stable order, nothing lost or repeated
            assert c.get(f"{base}/{kind}", params={"offset": full["count"]}).json()["data"] == []
            problem(c.get(f"{base}/{kind}", params={"limit": 0}), 400, "BAD_REQUEST")
            problem(c.get(f"{base}/{kind}", params={"offset": 2**63}), 400, "BAD_REQUEST")
            # The largest accepted offset is an empty page on PostgreSQL too (bigint OFFSET).
            from app.api.routes.sites import MAX_OFFSET

            r = c.get(f"{base}/{kind}", params={"offset": MAX_OFFSET, "limit": 5})
            assert r.status_code == 200 and r.json()["data"] == [], r.text
        ids = [n["node_id"] for n in c.get(f"{base}/nodes").json()["data"]]
        assert ids == sorted(ids)
    finally:
        _close(c)


def test_parallel_queries_during_replacement(replica, pg_url, tiny_bundle, tmp_path, clone, auth):
    c = replica("a", demo=True)
    try:
        data = c.app.state.services.settings.resolved_data_dir
        demo = json.loads((data / "demo" / "tiny-seed0" / "demo.json").read_text())["example"]
        bundles = [_variant(tiny_bundle, data / "in" / f"b{i}", f"b{i}", clone) for i in range(2)]
        results, lock, n_threads, per_thread = [], threading.Lock(), 6, 8
        started = threading.Barrier(n_threads + 1)

        def worker(i: int) -> None:
            started.wait()
            for j in range(per_thread):
                r = c.post("/v1/query", json={**demo, "options": {"top_k": 3, "refine_steps": 5}})
                with lock:
                    results.append((r.status_code, r.json().get("map_version")))

        with ThreadPoolExecutor(n_threads) as pool:
            futures = [pool.submit(worker, i) for i in range(n_threads)]
            started.wait()
            versions = [_put(c, b, auth)["version"] for b in bundles]
            for f in futures:
                f.result()
        assert versions == [2, 3]
        assert [s for s, _ in results if s != 200] == []
        assert {v for _, v in results} <= {1, 2, 3}
        assert c.post("/v1/query", json=demo).json()["map_version"] == 3
    finally:
        _close(c)


# ---------------------------------------------------------------------- several replicas
def test_replica_loads_a_map_it_never_saw_and_checks_hashes(replica, pg_url, tiny_bundle, tmp_path, clone,
                                                            auth, problem):
    a = replica("a", demo=True)
    try:
        b = replica("b")  # empty data dir, demo disabled: everything from the database
        try:
            eb = b.app.state.services.registry.peek(SITE, LEVEL)
            ea = a.app.state.services.registry.peek(SITE, LEVEL)
            assert eb is not None and (eb.version, eb.sha256) == (ea.version, ea.sha256)
            assert eb.bundle_path.is_relative_to(tmp_path / "b")
            m = b.get(f"/v1/admin/maps/{SITE}/{LEVEL}", headers=auth).json()
            assert m["loaded"] and m["bundle_path"] == str(eb.bundle_path)  # B's own copy, not A's
            assert not (tmp_path / "b" / "demo").exists()
        finally:
            _close(b)
        # Damage one stored blob: a new replica refuses the map (hash check) instead of serving it.
        eng = make_engine(pg_url)
        with eng.begin() as conn:
            sha = conn.execute(text("SELECT lf.sha256 FROM level_files lf WHERE lf.name = 'graph.npz'")).scalar()
            conn.execute(text("UPDATE blobs SET data = overlay(data placing '\\xdeadbeefdeadbeef'::bytea from 100) "
                              "WHERE sha256 = :s"), {"s": sha})
        c = replica("c")
        try:
            ready = c.get("/readyz").json()
            assert len(ready["load_failures"]) == 1 and "corrupt" in ready["load_failures"][0]
            q = {"site_id": SITE, "goal": {"text": "a bench"}, "start": {"level_name": LEVEL, "position":
                 {"x": 20.0, "y": 8.0, "z": 1.2}, "yaw": 0.0}}
            problem(c.post("/v1/query", json=q), 503, "MAP_UNAVAILABLE")
            # Re-importing through A repairs the blob; C picks the new version up by itself.
            data = a.app.state.services.settings.resolved_data_dir
            assert _put(a, _variant(tiny_bundle, data / "in" / "fix", "fix", clone), auth)["version"] == 2
            _wait_version(c, 2)
            assert c.post("/v1/query", json=q).json()["map_version"] == 2
        finally:
            _close(c)
        with eng.connect() as conn:
            data = conn.execute(text("SELECT data FROM blobs WHERE sha256 = :s"), {"s": sha}).scalar()
        assert hashlib.sha256(data).hexdigest() == sha
        eng.dispose()
    finally:
        _close(a)


def test_notify_brings_swaps_before_the_poll(replica, pg_url, tiny_bundle, tmp_path, clone, auth):
    """With a 60 s poll, a swap through A reaches B within seconds: LISTEN/NOTIFY."""
    a = replica("a", demo=True, sync_interval_s=60)
    b = replica("b", sync_interval_s=60)
    try:
        sync = b.app.state.services.sync
        t0 = time.monotonic()
        while not sync.listening and time.monotonic() - t0 < 10:
            time.sleep(0.05)
        assert sync.status()["mode"] == "listen+poll" and sync.listening
        data = a.app.state.services.settings.resolved_data_dir
        _put(a, _variant(tiny_bundle, data / "in" / "n", "n", clone), auth)
        took = _wait_version(b, 2, timeout=15)
        assert sync.notifications >= 1
        print(f"B served v2 {took:.2f} s after A's PUT returned (poll interval 60 s)")
        assert b.get("/healthz").json()["sync"]["notifications"] >= 1
    finally:
        _close(a, b)


def test_polling_fallback_and_delete_propagate(replica, pg_url, tiny_bundle, tmp_path, clone, auth, problem):
    a = replica("a", demo=True, listen=False, sync_interval_s=0.3)
    b = replica("b", listen=False, sync_interval_s=0.3)
    try:
        assert b.app.state.services.sync.status()["mode"] == "poll"
        data = a.app.state.services.settings.resolved_data_dir
        _put(a, _variant(tiny_bundle, data / "in" / "p", "p", clone), auth)
        assert _wait_version(b, 2, timeout=15) < 15
        assert a.delete(f"/v1/admin/maps/{SITE}/{LEVEL}", headers=auth).status_code == 204
        _wait_version(b, None)
        q = {"site_id": SITE, "goal": {"text": "a bench"}, "start": {"level_name": LEVEL, "position":
             {"x": 20.0, "y": 8.0, "z": 1.2}, "yaw": 0.0}}
        problem(b.post("/v1/query", json=q), 404, "UNKNOWN_SITE")
        # Re-created through B: the version continues (3), and A follows.
        _put(b, clone(tiny_bundle, tmp_path / "b" / "in" / "again"), auth)
        _wait_version(a, 3)
        # A stale entry is never installed over a newer one, nor after a delete.
        from app.registry import LoadedMap

        reg = b.app.state.services.registry
        cur = reg.peek(SITE, LEVEL)
        reg.install(LoadedMap(SITE, LEVEL, 2, "old", cur.bundle_path, cur.map))
        assert reg.peek(SITE, LEVEL) is cur
    finally:
        _close(a, b)


def test_concurrent_replacements_through_two_replicas_get_distinct_versions(replica, pg_url, tiny_bundle,
                                                                           tmp_path, clone, auth):
    a = replica("a", demo=True)
    b = replica("b")
    try:
        ba = _variant(tiny_bundle, tmp_path / "a" / "in" / "x", "x", clone)
        bb = _variant(tiny_bundle, tmp_path / "b" / "in" / "y", "y", clone)
        with ThreadPoolExecutor(2) as pool:
            fa, fb = pool.submit(_put, a, ba, auth), pool.submit(_put, b, bb, auth)
            versions = sorted([fa.result()["version"], fb.result()["version"]])
        assert versions == [2, 3]
        _wait_version(a, 3)
        _wait_version(b, 3)
        state = _db_state(pg_url)
        assert [v for _, _, v, _ in state["levels"]] == [3] and [v for _, _, v, _ in state["heads"]] == [3]
        ea, eb = a.app.state.services.registry.peek(SITE, LEVEL), b.app.state.services.registry.peek(SITE, LEVEL)
        assert ea.sha256 == eb.sha256 == state["levels"][0][3]
    finally:
        _close(a, b)


def test_demo_is_built_once_when_replicas_start_together(replica, pg_url, tmp_path):
    """Two replicas start at once on an empty database, both configured with the demo: one
    imports it (the advisory lock), the other waits and loads it from the database."""
    clients = [None, None]

    def start(i: int) -> None:
        clients[i] = replica(f"r{i}", demo=True)

    threads = [threading.Thread(target=start, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(180)
    try:
        assert all(clients)
        state = _db_state(pg_url)
        assert [(s, lv, v) for s, lv, v, _ in state["levels"]] == [(SITE, LEVEL, 1)]
        imported = [c.get("/metrics").text.count('lamp_map_imports_total{outcome="created"} 1.0') for c in clients]
        assert sorted(imported) == [0, 1]
        for c in clients:
            assert c.app.state.services.registry.peek(SITE, LEVEL).version == 1
    finally:
        _close(*[c for c in clients if c is not None])


def test_health_reports_database_and_map_versions(replica, pg_url, tmp_path):
    c = replica("a", demo=True)
    try:
        for path in ("/healthz", "/readyz"):
            body = c.get(path).json()
            assert body["database"]["ok"] is True and body["database"]["backend"] == "postgresql"
            assert [(m["site_id"], m["level_name"], m["version"]) for m in body["maps"]] == [(SITE, LEVEL, 1)]
            assert len(body["maps"][0]["sha256"]) == 64
            assert body["sync"]["mode"] == "listen+poll" and body["sync"]["interval_s"] == 0.5
        # The database is unreachable: health says so (still 200), and queries are answered
        # from memory meanwhile.
        from sqlalchemy.engine import make_url

        from app.replicas import free_port

        services = c.app.state.services
        original = services.db
        services.db = make_engine(make_url(pg_url).set(port=free_port()).render_as_string(hide_password=False))
        try:
            for path in ("/healthz", "/readyz"):
                r = c.get(path)
                assert r.status_code == 200 and r.json()["database"]["ok"] is False, r.text
                assert r.json()["database"]["error"] and r.json()["maps"][0]["version"] == 1
            demo = json.loads((services.settings.resolved_data_dir / "demo" / "tiny-seed0" / "demo.json")
                              .read_text())["example"]
            assert c.post("/v1/query", json=demo).status_code == 200
        finally:
            services.db.dispose()
            services.db = original
    finally:
        _close(c)

"""Maps shared through the database on SQLite (the default backend): two apps on one
database file, each with its own data dir, follow each other's swaps by polling; the
registry never goes back to an older version."""

from __future__ import annotations

import time

import numpy as np

from app.registry import LoadedMap, MapRegistry


def test_registry_versions_only_move_forward():
    reg = MapRegistry()
    from types import SimpleNamespace

    e = lambda v: LoadedMap("s", "L1", v, f"sha{v}", None, SimpleNamespace(elevation=0.0))  # noqa: E731
    assert reg.install(e(2)) is None
    assert reg.install(e(1)).version == 2 and reg.peek("s", "L1").version == 2  # stale: refused
    assert reg.install(e(2)).version == 2  # same version again: kept as is
    reg.install(e(3))
    assert reg.remove("s", "L1", version=2) is None and reg.peek("s", "L1").version == 3  # older delete ignored
    assert reg.remove("s", "L1", version=3).version == 3 and reg.peek("s", "L1") is None
    reg.install(e(3))  # the deleted version does not come back
    assert reg.peek("s", "L1") is None
    reg.install(e(4))
    assert reg.peek("s", "L1").version == 4
    assert reg.versions() == [{"site_id": "s", "level_name": "L1", "version": 4, "sha256": "sha4", "resident": True}]


def test_two_apps_on_one_sqlite_file_follow_swaps_by_polling(tmp_path, served_app, app_client, tiny_cache, clone,
                                                            admin_key, auth):
    from app.settings import load_settings

    url = f"sqlite:///{tmp_path / 'shared.db'}"
    a = served_app(tiny_cache, tmp_path / "a", database_url=url, sync_interval_s=0.2)
    try:
        b = app_client(load_settings(data_dir=tmp_path / "b", database_url=url, demo_preset="none", viewer=False,
                                     admin_keys=admin_key, torch_threads=0, sync_interval_s=0.2))
        try:
            rb = b.app.state.services.registry
            first = rb.peek("sim-tiny", "L1")
            assert first is not None and first.version == 1
            # B never saw the bundle: it wrote its own copy from the database's blobs.
            assert first.bundle_path.is_relative_to(tmp_path / "b" / "maps")
            assert b.get("/healthz").json()["sync"]["mode"] == "poll"
            src = tmp_path / "a" / "demo" / "tiny-seed0" / "bundles" / "L1"
            clone(src, tmp_path / "a" / "in", meta={"note": "second"})
            r = a.put("/v1/admin/maps/sim-tiny/L1", json={"path": "in"}, headers=auth)
            assert r.status_code == 200 and r.json()["version"] == 2, r.text
            t0 = time.monotonic()
            while (rb.peek("sim-tiny", "L1").version < 2) and time.monotonic() - t0 < 20:
                time.sleep(0.05)
            took = time.monotonic() - t0
            assert rb.peek("sim-tiny", "L1").version == 2, "B did not follow the swap"
            print(f"B followed the swap in {took:.2f} s (poll every 0.2 s)")
            body = {"site_id": "sim-tiny", "goal": {"text": "a bench"},
                    "start": {"level_name": "L1", "position": {"x": 20.0, "y": 8.0, "z": 1.2}, "yaw": 0.0}}
            answers = [x.post("/v1/query", json=body).json() for x in (a, b)]
            assert [d["map_version"] for d in answers] == [2, 2]
            assert np.allclose([answers[0]["goal"]["score"]], [answers[1]["goal"]["score"]])
            ready = b.get("/readyz").json()
            assert ready["database"]["ok"] and ready["maps"][0]["version"] == 2
        finally:
            b.__exit__(None, None, None)
    finally:
        a.__exit__(None, None, None)


def test_damaged_local_copy_is_rewritten_from_the_database(tmp_path, served_app, tiny_cache, auth):
    """A replica's own copy fails its hash check at start-up: it is written out again from
    the database's blobs, and the map is served."""
    data = tmp_path / "d"
    c = served_app(tiny_cache, data)
    try:
        stored = c.app.state.services.registry.peek("sim-tiny", "L1").bundle_path
    finally:
        c.__exit__(None, None, None)
    with open(stored / "field.safetensors", "r+b") as fh:
        fh.seek(200)
        fh.write(b"garbage!")
    c = served_app(tiny_cache, data)
    try:
        assert c.get("/readyz").json()["load_failures"] == []
        assert c.app.state.services.registry.peek("sim-tiny", "L1").version == 1
        from lamp_core.bundle import verify_bundle

        verify_bundle(stored)  # the copy on disk is whole again
    finally:
        c.__exit__(None, None, None)


def test_a_query_overtaken_by_a_swap_is_answered_on_the_new_version(fresh_tiny_client, tiny_query):
    """A swap lands while a query runs (here: installed from inside the query): the answer is
    computed again on the new version, so no answer is older than one already given."""
    c = fresh_tiny_client
    services = c.app.state.services
    engine, reg = services.engine, services.registry
    real = engine._query
    calls = []

    def query_then_swap(req):
        resp = real(req)
        if not calls:
            cur = reg.peek("sim-tiny", "L1")
            reg.install(LoadedMap(cur.site_id, cur.level_name, cur.version + 1, cur.sha256, cur.bundle_path, cur.map))
        calls.append(resp["map_version"])
        return resp

    engine._query = query_then_swap
    try:
        d = c.post("/v1/query", json=tiny_query).json()
    finally:
        engine._query = real
    assert calls == [1, 2] and d["map_version"] == 2
    assert c.post("/v1/query", json=tiny_query).json()["map_version"] == 2

"""Health, metrics, request ids, errors and auth on an app without maps (no map build needed)."""

from __future__ import annotations

import pytest

QUERY = {"site_id": "nowhere", "goal": {"text": "a bench"},
         "start": {"level_name": "L1", "position": {"x": 0, "y": 0, "z": 0}, "yaw": 0.0}}


def test_health_endpoints(empty_client):
    assert empty_client.get("/livez").json() == {"status": "alive"}
    r = empty_client.get("/readyz")
    assert r.status_code == 200 and r.json()["status"] == "ready" and r.json()["maps_loaded"] == 0
    h = empty_client.get("/healthz").json()
    assert h["status"] == "ok" and h["ready"] is True and h["maps_loaded"] == 0


def test_readyz_503_until_ready(make_settings, problem):
    from fastapi.testclient import TestClient

    from app.main import create_app

    assert_problem = problem

    app = create_app(make_settings())
    with TestClient(app, raise_server_exceptions=False) as c:
        services = app.state.services
        services.readiness.wait(30)
        services.readiness.set("building_demo", "building")
        body = assert_problem(c.get("/readyz"), 503, "NOT_READY")
        assert "building" in body["detail"]
        r = c.get("/readyz")
        assert int(r.headers["retry-after"]) > 0
        # Queries for sites not loaded yet are NOT_READY (not UNKNOWN_SITE) while starting.
        r = c.post("/v1/query", json=QUERY)
        assert_problem(r, 503, "NOT_READY")
        assert "retry-after" in r.headers
        assert c.get("/healthz").json()["ready"] is False
        services.readiness.set("ready", "ok")
        assert c.get("/readyz").status_code == 200


def test_metrics_exposition(empty_client):
    empty_client.post("/v1/query", json=QUERY)
    empty_client.post("/v1/query", content=b"{bad json", headers={"content-type": "application/json"})
    r = empty_client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    text = r.text
    assert 'lamp_queries_total{outcome="unknown_site"} 1.0' in text
    assert 'lamp_queries_total{outcome="bad_request"} 1.0' in text
    assert "lamp_maps_loaded 0.0" in text
    assert 'lamp_query_stage_seconds_bucket{le="0.001",stage="coarse"}' in text
    assert "a bench" not in text  # never query text in labels


def test_request_id_echo(empty_client):
    r = empty_client.get("/livez", headers={"X-Request-ID": "robot-7.req:42"})
    assert r.headers["x-request-id"] == "robot-7.req:42"
    r = empty_client.get("/livez", headers={"X-Request-ID": "bad id with spaces"})
    assert r.headers["x-request-id"] != "bad id with spaces" and len(r.headers["x-request-id"]) == 32
    tp = "00-4bf92f3577b34da6a3ce929d0e0e4736-00f067aa0ba902b7-01"
    assert empty_client.get("/livez", headers={"traceparent": tp}).headers["x-request-id"] == \
        "4bf92f3577b34da6a3ce929d0e0e4736"
    r = empty_client.post("/v1/query", json=QUERY, headers={"X-Request-ID": "abc-123"})
    assert r.json()["request_id"] == "abc-123"


def test_unknown_site(empty_client, problem):
    body = problem(empty_client.post("/v1/query", json=QUERY), 404, "UNKNOWN_SITE")
    assert body["instance"] == "/v1/query" and body["type"] == "/problems/unknown-site"
    problem(empty_client.get("/v1/sites/nowhere"), 404, "UNKNOWN_SITE")
    problem(empty_client.get("/v1/sites/nowhere/levels/L1/nodes"), 404, "UNKNOWN_SITE")
    problem(empty_client.get("/v1/sites/nowhere/levels/L1/heatmap", params={"text": "x"}), 404, "UNKNOWN_SITE")
    # The problem type is documented on the service.
    page = empty_client.get(body["type"])
    assert page.status_code == 200 and "UNKNOWN_SITE" in page.text


def test_malformed_json_and_validation(empty_client, problem):
    body = problem(empty_client.post("/v1/query", content=b'{"site_id": ', headers={"content-type": "application/json"}),
                   400, "BAD_REQUEST")
    assert "JSON" in body["detail"]
    body = problem(empty_client.post("/v1/query", json={"site_id": "x", "goal": {"txt": "a"},
                                                        "start": QUERY["start"]}), 400, "BAD_REQUEST")
    pointers = {e["pointer"] for e in body["errors"]}
    assert "/goal/txt" in pointers
    body = problem(empty_client.post("/v1/query", json={"goal": {"text": "a"}, "start": QUERY["start"]}),
                   400, "BAD_REQUEST")
    assert {"pointer": "/site_id", "detail": "Field required"} in body["errors"]
    body = problem(empty_client.post("/v1/query", json={**QUERY, "options": {"top_k": 0}}), 400, "BAD_REQUEST")
    assert body["errors"][0]["pointer"] == "/options/top_k"
    problem(empty_client.post("/v1/query", content=b"hello", headers={"content-type": "text/plain"}),
            415, "UNSUPPORTED_MEDIA_TYPE")  # a query body must be declared as JSON


@pytest.mark.parametrize("start,pointer", [
    ({"level_name": "L1", "position": {"x": 0, "y": 0}}, "/start"),  # no yaw
    ({"level_name": "L1", "pose": {"position": {"x": 0, "y": 0, "z": 0}}}, "/start/pose"),
    ({"level_name": "L1", "pose": {"position": {"x": 0, "y": 0, "z": 0}, "yaw": 0,
                                   "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}, "/start/pose"),
    ({"level_name": "L1", "pose": {"position": {"x": "a", "y": 0, "z": 0},
                                   "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}, "/start/pose/position/x"),
])
def test_malformed_pose_is_bad_pose(empty_client, problem, start, pointer):
    body = problem(empty_client.post("/v1/query", json={**QUERY, "start": start}), 422, "BAD_POSE")
    assert pointer in {e["pointer"] for e in body["errors"]}


def test_unknown_route_and_method(empty_client, problem):
    problem(empty_client.get("/v1/nothing"), 404, "NOT_FOUND")
    problem(empty_client.get("/v1/query"), 405, "METHOD_NOT_ALLOWED")


def test_payload_too_large(make_settings, problem):
    from fastapi.testclient import TestClient

    from app.main import create_app

    app = create_app(make_settings(max_body_bytes=2048))
    with TestClient(app, raise_server_exceptions=False) as c:
        big = {**QUERY, "goal": {"text": "x" * 5000}}
        body = problem(c.post("/v1/query", json=big), 413, "PAYLOAD_TOO_LARGE")
        assert "2048" in body["detail"]

        def chunks():  # no Content-Length: counted while streaming
            for _ in range(10):
                yield b" " * 1000

        problem(c.post("/v1/query", content=chunks(), headers={"content-type": "application/json"}),
                413, "PAYLOAD_TOO_LARGE")


def test_internal_error_is_problem_without_trace(empty_client, problem, monkeypatch):
    services = empty_client.app.state.services

    def boom(*a, **k):
        raise RuntimeError("secret internals")

    monkeypatch.setattr(services.engine, "query", boom)
    body = problem(empty_client.post("/v1/query", json=QUERY), 500, "INTERNAL")
    assert "secret internals" not in body["detail"] and body["request_id"] in body["detail"]


# ---------------------------------------------------------------------- auth
def test_admin_needs_bearer(empty_client, problem, admin_key):
    ADMIN_KEY = admin_key
    r = empty_client.get("/v1/admin/maps")
    problem(r, 401, "UNAUTHORIZED")
    assert r.headers["www-authenticate"].startswith("Bearer")
    r = empty_client.get("/v1/admin/maps", headers={"Authorization": "Basic dXNlcjpwYXNz"})
    problem(r, 401, "UNAUTHORIZED")
    assert "Bearer" in r.headers["www-authenticate"]
    problem(empty_client.get("/v1/admin/maps", headers={"Authorization": "Bearer wrong-key-wrong-key"}),
            403, "FORBIDDEN")
    r = empty_client.get("/v1/admin/maps", headers={"Authorization": f"Bearer {ADMIN_KEY}"})
    assert r.status_code == 200 and r.json() == {"data": [], "count": 0}
    # Writes are refused before any body is read.
    problem(empty_client.post("/v1/admin/maps", json={"path": "x"}), 401, "UNAUTHORIZED")
    problem(empty_client.delete("/v1/admin/maps/a/b", headers={"Authorization": "Bearer nope-nope-nope-nope"}),
            403, "FORBIDDEN")


def test_no_keys_configured_forbids(make_settings, problem):
    from fastapi.testclient import TestClient

    from app.main import create_app

    with TestClient(create_app(make_settings(admin_keys="")), raise_server_exceptions=False) as c:
        body = problem(c.get("/v1/admin/maps", headers={"Authorization": "Bearer anything-anything"}),
                       403, "FORBIDDEN")
        assert "LAMP_ADMIN_KEYS" in body["detail"]


def test_import_path_outside_data_dir_refused(empty_client, problem, tmp_path, auth):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "bundle.json").write_text("{}")
    body = problem(empty_client.post("/v1/admin/maps", json={"path": str(outside)}, headers=auth),
                   422, "PATH_NOT_ALLOWED")
    assert "LAMP_DATA_DIR" in body["detail"]
    problem(empty_client.post("/v1/admin/maps", json={"path": "../outside"}, headers=auth), 422, "PATH_NOT_ALLOWED")
    # A symlink inside the data dir that points outside is refused too.
    link = tmp_path / "data" / "sneaky"
    link.symlink_to(outside, target_is_directory=True)
    problem(empty_client.post("/v1/admin/maps", json={"path": "sneaky"}, headers=auth), 422, "PATH_NOT_ALLOWED")
    problem(empty_client.post("/v1/admin/maps", json={"path": "missing"}, headers=auth), 422, "PATH_NOT_ALLOWED")
    problem(empty_client.post("/v1/admin/maps", content=b"abc", headers={**auth, "content-type": "text/csv"}),
            415, "UNSUPPORTED_MEDIA_TYPE")
    problem(empty_client.post("/v1/admin/maps", content=b"not an archive at all",
                              headers={**auth, "content-type": "application/gzip"}), 422, "BAD_ARCHIVE")


def test_landing_and_docs(empty_client):
    r = empty_client.get("/")
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    assert 'href="/docs"' in r.text and "viewer" in r.text.lower()
    assert empty_client.get("/docs").status_code == 200
    spec = empty_client.get("/openapi.json").json()
    assert "/v1/query" in spec["paths"] and "simulated" in spec["info"]["description"]
    ex = spec["paths"]["/v1/query"]["post"]["requestBody"]["content"]["application/json"]["examples"]
    assert "text_goal" in ex
    assert spec["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"


def test_startup_failure_reported_by_readyz(make_settings, problem, monkeypatch):
    """A demo build that fails leaves the process alive and /readyz explaining why."""
    from fastapi.testclient import TestClient

    import app.demo
    from app.main import create_app

    def broken(*a, **k):
        raise RuntimeError("simulator exploded")

    monkeypatch.setattr(app.demo, "build_demo", broken)
    application = create_app(make_settings(demo_preset="tiny"))
    with TestClient(application, raise_server_exceptions=False) as c:
        assert application.state.services.readiness.wait(30) is False
        body = problem(c.get("/readyz"), 503, "NOT_READY")
        assert "failed" in body["detail"] and "simulator exploded" in body["detail"]
        assert c.get("/livez").status_code == 200


def test_postgres_ddl_compiles():
    """The migration renders for PostgreSQL too (offline mode: no server needed)."""
    import contextlib
    import io

    from alembic import command

    from app.db import alembic_config

    cfg = alembic_config("postgresql+psycopg://lamp:secret@localhost/lamp")
    buf = io.StringIO()
    cfg.output_buffer = buf
    with contextlib.redirect_stdout(buf):
        command.upgrade(cfg, "head", sql=True)
    sql = buf.getvalue()
    assert "CREATE TABLE levels" in sql and "TIMESTAMP WITH TIME ZONE" in sql and "ON DELETE CASCADE" in sql


def test_torch_threads_applied_and_restored(make_settings):
    import torch
    from fastapi.testclient import TestClient

    from app.main import create_app

    import threading

    def threads_in_new_thread() -> int:
        # torch applies its global setting to each thread at that thread's first use.
        out = []
        t = threading.Thread(target=lambda: out.append(torch.get_num_threads()))
        t.start()
        t.join()
        return out[0]

    before = threads_in_new_thread()
    app = create_app(make_settings(torch_threads=1))
    with TestClient(app) as c:
        assert app.state.services.readiness.wait(30)
        assert threads_in_new_thread() == 1
        assert c.get("/readyz").status_code == 200
        assert c.get("/healthz").json()["torch_threads"]["threads"] == 1  # reported
    assert threads_in_new_thread() == before


@pytest.mark.slow
def test_build_demo_from_scratch_then_cached(tmp_path):
    """The embedded demo: simulate + build once, then reuse the cache (no second build)."""
    import json

    from app.demo import build_demo

    msgs: list[str] = []
    demo = build_demo(tmp_path, "tiny", 0, progress=msgs.append)
    assert demo.site_id == "sim-tiny" and len(demo.bundles) == 1
    assert (demo.bundles[0] / "bundle.json").is_file()
    assert json.loads((demo.bundles[0] / "bundle.json").read_text())["simulated"] is True
    assert demo.example["site_id"] == "sim-tiny" and demo.example["goal"]["text"]
    assert any("simulated" in m for m in msgs)
    again: list[str] = []
    assert build_demo(tmp_path, "tiny", 0, progress=again.append) == demo
    assert len(again) == 1 and "reusing" in again[0]
    assert not [p for p in (tmp_path / "demo").iterdir() if p.name.startswith(".")]  # no temp dirs left

"""The service's ViewerBackend: same JSON as POST /v1/query, live subscription, extras."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from lamp_core.errors import QueryError


def _backend(client):
    return client.app.state.services.backend


def test_protocol_conformance(tiny_client):
    web_backend = pytest.importorskip("web.backend")
    b = _backend(tiny_client)
    web_backend.check_backend(b)
    assert isinstance(b, web_backend.ViewerBackend)
    for name in web_backend.OPTIONAL_METHODS:
        assert web_backend.optional_method(b, name) is not None


def test_list_sites_and_get_map(tiny_client):
    b = _backend(tiny_client)
    (site,) = b.list_sites()
    assert site["site_id"] == "sim-tiny" and site["simulated"] is True
    (lv,) = site["levels"]
    m = b.get_map("sim-tiny", "L1")
    assert lv["level_name"] == "L1" and lv["node_count"] == len(m.graph.poses)
    assert m is tiny_client.app.state.services.registry.get("sim-tiny", "L1").map
    with pytest.raises(QueryError) as ei:
        b.get_map("sim-tiny", "nope")
    assert ei.value.code == "UNKNOWN_LEVEL"


def test_query_same_json_as_http(tiny_client, tiny_query, comparable):
    b = _backend(tiny_client)
    via_backend = b.query(tiny_query)
    via_http = tiny_client.post("/v1/query", json=tiny_query).json()
    assert comparable(via_backend) == comparable(via_http)


def test_query_errors_carry_codes(tiny_client, tiny_query):
    b = _backend(tiny_client)
    with pytest.raises(QueryError) as ei:
        b.query({**tiny_query, "site_id": "elsewhere"})
    assert ei.value.code == "UNKNOWN_SITE"
    with pytest.raises(QueryError) as ei:
        b.query({**tiny_query, "goal": {"text": ""}})
    assert ei.value.code == "EMPTY_TEXT" and ei.value.pointer == "/goal/text"
    with pytest.raises(QueryError) as ei:
        b.query({**tiny_query, "start": {"level_name": "L1"}})
    assert ei.value.code == "BAD_REQUEST"


def test_subscribe_gets_http_queries(tiny_client, tiny_query):
    b = _backend(tiny_client)
    got: list[tuple[dict, dict]] = []
    seen = threading.Event()

    def cb(req, resp):
        got.append((req, resp))
        seen.set()

    unsubscribe = b.subscribe(cb)
    try:
        r = tiny_client.post("/v1/query", json=tiny_query).json()
        assert seen.wait(5)
        req, resp = got[0]
        assert req["site_id"] == "sim-tiny" and req["goal"]["text"] == tiny_query["goal"]["text"]
        assert resp["query_id"] == r["query_id"] and resp["goal"] == r["goal"]
        # Failed queries and the viewer's own queries are not published.
        tiny_client.post("/v1/query", json={**tiny_query, "site_id": "elsewhere"})
        b.query(tiny_query)
        tiny_client.app.state.services.engine.feed.flush()
        assert len(got) == 1
    finally:
        unsubscribe()
    tiny_client.post("/v1/query", json=tiny_query)
    tiny_client.app.state.services.engine.feed.flush()
    assert len(got) == 1


def test_subscriber_errors_do_not_break_queries(tiny_client, tiny_query):
    b = _backend(tiny_client)
    calls = []

    def bad(req, resp):
        calls.append(1)
        raise RuntimeError("viewer bug")

    unsubscribe = b.subscribe(bad)
    try:
        for _ in range(2):
            assert tiny_client.post("/v1/query", json=tiny_query).status_code == 200
        tiny_client.app.state.services.engine.feed.flush()
        assert len(calls) == 2
    finally:
        unsubscribe()


def test_extras(tiny_client):
    from lamp_core.encoders import get_encoder

    b = _backend(tiny_client)
    m = b.get_map("sim-tiny", "L1")
    z = get_encoder(m.encoder_id).embed_text(["a bench"])[0]
    sims = b.node_similarities("sim-tiny", "L1", "a bench")
    assert sims.shape == (len(m.graph.poses),) and np.allclose(sims, m.node_similarities(z), atol=1e-6)
    hm = b.heatmap("sim-tiny", "L1", "a bench", None, 4.0)
    assert hm.sims.shape == (len(hm.ys), len(hm.xs))
    t = b.traversal_points("sim-tiny", "L1")
    assert t is None or (t.ndim == 2 and t.shape[1] == 3)
    with pytest.raises(QueryError) as ei:
        b.node_similarities("sim-tiny", "L1", "  ")
    assert ei.value.code == "EMPTY_TEXT"


def test_viewer_starts_and_stops_with_the_service(tiny_cache, tmp_path, served_app):
    """With LAMP_VIEWER on, the service starts web.viewer on its backend (port 0: any free
    port), links it from the landing page and stops it on shutdown."""
    import time

    pytest.importorskip("web.viewer")
    c = served_app(tiny_cache, tmp_path / "d", viewer=True, viewer_port=0)
    try:
        s = c.app.state.services
        deadline = time.monotonic() + 60
        while s.viewer is None and s.viewer_error is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert s.viewer is not None, s.viewer_error
        port = s.viewer.port
        assert port > 0
        assert f":{port}/" in c.get("/").text
        assert c.get("/healthz").json()["viewer"] is True
    finally:
        c.__exit__(None, None, None)
    import socket

    deadline = time.monotonic() + 10
    while True:  # the viewer's port is free again after shutdown
        with socket.socket() as sock:
            try:
                sock.bind(("127.0.0.1", port))
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
        time.sleep(0.2)


def test_missing_viewer_is_logged_not_fatal(tiny_cache, tmp_path, served_app, monkeypatch):
    import builtins
    import time

    real_import = builtins.__import__

    def no_web(name, *a, **k):
        if name == "web.viewer" or name.startswith("web.viewer"):
            raise ImportError("web.viewer is not installed")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_web)
    c = served_app(tiny_cache, tmp_path / "d", viewer=True, viewer_port=0)
    try:
        s = c.app.state.services
        deadline = time.monotonic() + 30
        while s.viewer_error is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert s.viewer is None and "unavailable" in s.viewer_error
        assert c.get("/readyz").status_code == 200
        assert "not running" in c.get("/").text
    finally:
        c.__exit__(None, None, None)

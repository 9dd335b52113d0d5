"""Read keys (LAMP_READ_KEYS) on every protected route, the per-client query rate limit (429 +
Retry-After), CORS (preflight allowed and refused, as problems) and the SIGTERM drain's 503."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from tests.app.conftest import ADMIN_KEY

READ_KEY = "read-key-0123456789abcdef"
QUERY = {"site_id": "nowhere", "goal": {"text": "a bench"},
         "start": {"level_name": "L1", "position": {"x": 0, "y": 0, "z": 0}, "yaw": 0.0}}


def _client(make_settings, **kw):
    from app.main import create_app

    app = create_app(make_settings(**kw))
    return app, TestClient(app, raise_server_exceptions=False)


def _protected(app) -> list[tuple[str, str]]:
    """(method, url) of every route under the read paths, path parameters filled in."""
    from app.main import READ_PATHS
    from app.metrics import _flat_routes

    out = []
    for r in _flat_routes(app):
        path = getattr(r, "path", "")
        if any(path == p or path.startswith(p + "/") for p in READ_PATHS):
            url = path.replace("{site_id}", "nowhere").replace("{level_name}", "L1")
            url += "?text=a+bench" if url.endswith("/heatmap") else ""
            for method in sorted(getattr(r, "methods", None) or {"GET"}):
                if method != "HEAD":
                    out.append((method, url))
    return out


def _call(c: TestClient, method: str, url: str, **headers):
    return c.request(method, url, json=QUERY if method == "POST" else None, headers=headers)


def test_read_keys_guard_every_read_route(make_settings, problem):
    app, c = _client(make_settings, read_keys=READ_KEY)
    with c:
        assert app.state.services.readiness.wait(30)
        routes = _protected(app)
        assert {u.split("?")[0] for _, u in routes} >= {
            "/v1/query", "/query", "/v1/sites", "/v1/sites/nowhere", "/v1/sites/nowhere/levels/L1/nodes",
            "/v1/sites/nowhere/levels/L1/edges", "/v1/sites/nowhere/levels/L1/heatmap", "/metrics"}
        for method, url in routes:
            r = _call(c, method, url)
            problem(r, 401, "UNAUTHORIZED")
            assert r.headers["www-authenticate"].startswith('Bearer realm="lamp"'), url
            problem(_call(c, method, url, Authorization="Basic dXNlcjpwYXNz"), 401, "UNAUTHORIZED")
            problem(_call(c, method, url, Authorization="Bearer not-a-key-at-all-0000"), 403, "FORBIDDEN")
            for key in (READ_KEY, ADMIN_KEY):  # a read key, or an admin key, reads
                r = _call(c, method, url, Authorization=f"Bearer {key}")
                assert r.status_code not in (401, 403), (method, url, r.text)
        # Open: health checks, the landing page, the docs, the problem types.
        for url in ("/livez", "/readyz", "/healthz", "/", "/openapi.json", "/problems"):
            assert c.get(url).status_code == 200, url
        # Admin routes still take admin keys only.
        problem(c.delete("/v1/admin/maps/nowhere/L1", headers={"Authorization": f"Bearer {READ_KEY}"}), 403,
                "FORBIDDEN")


def test_reads_are_open_without_read_keys(empty_client):
    assert empty_client.get("/v1/sites").status_code == 200
    assert empty_client.get("/metrics").status_code == 200
    assert empty_client.post("/v1/query", json=QUERY).status_code == 404  # UNKNOWN_SITE, not 401


def test_openapi_documents_the_optional_read_key(empty_client):
    doc = empty_client.get("/openapi.json").json()
    assert doc["components"]["securitySchemes"]["ReadKey"]["scheme"] == "bearer"
    assert doc["paths"]["/v1/query"]["post"]["security"] == [{}, {"ReadKey": []}]
    assert "429" in doc["paths"]["/v1/query"]["post"]["responses"]
    assert "security" not in doc["paths"]["/livez"]["get"]


def test_query_rate_limit_per_client_429_with_retry_after(make_settings, problem):
    app, c = _client(make_settings, query_rate_limit="3/minute")
    with c:
        assert app.state.services.readiness.wait(30)
        a = {**QUERY, "client_id": "amr-1"}
        assert [c.post("/v1/query", json=a).status_code for _ in range(3)] == [404] * 3
        r = c.post("/v1/query", json=a)
        problem(r, 429, "RATE_LIMITED")
        assert 1 <= int(r.headers["retry-after"]) <= 60
        assert c.post("/v1/query", json={**QUERY, "client_id": "amr-2"}).status_code == 404  # its own budget
        problem(c.post("/query", json=a), 429, "RATE_LIMITED")  # the alias shares the limit
        text = c.get("/metrics").text
        assert "lamp_rate_limited_total 2.0" in text and 'lamp_queries_total{outcome="rate_limited"} 2.0' in text


def test_rate_limit_counts_a_read_key_as_one_client(make_settings, problem):
    app, c = _client(make_settings, query_rate_limit="2/minute", read_keys=READ_KEY)
    with c:
        assert app.state.services.readiness.wait(30)
        auth = {"Authorization": f"Bearer {READ_KEY}"}
        for i in range(2):
            assert c.post("/v1/query", json={**QUERY, "client_id": f"r{i}"}, headers=auth).status_code == 404
        problem(c.post("/v1/query", json={**QUERY, "client_id": "r9"}, headers=auth), 429, "RATE_LIMITED")


@pytest.mark.parametrize("spec", ["lots", "5/fortnight", "0/second x"])
def test_bad_rate_limit_is_a_settings_error(spec):
    from app.settings import SettingsError, load_settings

    with pytest.raises(SettingsError, match="LAMP_QUERY_RATE_LIMIT"):
        load_settings(query_rate_limit=spec)


def test_bad_cors_origin_is_a_settings_error():
    from app.settings import SettingsError, load_settings

    with pytest.raises(SettingsError, match="LAMP_CORS_ORIGINS"):
        load_settings(cors_origins="https://ok.example, not an origin")
    assert load_settings(cors_origins="https://a.example/, *").cors_origin_list == ["https://a.example", "*"]


def test_cors_preflight_and_simple_requests(make_settings, problem):
    origin = "https://dash.example:8443"
    app, c = _client(make_settings, cors_origins=origin, read_keys=READ_KEY)
    with c:
        assert app.state.services.readiness.wait(30)
        r = c.options("/v1/query", headers={"Origin": origin, "Access-Control-Request-Method": "POST",
                                            "Access-Control-Request-Headers": "authorization,content-type"})
        assert r.status_code == 200, r.text
        assert r.headers["access-control-allow-origin"] == origin
        assert "authorization" in r.headers["access-control-allow-headers"].lower()
        r = c.post("/v1/query", json=QUERY, headers={"Origin": origin, "Authorization": f"Bearer {READ_KEY}"})
        assert r.status_code == 404 and r.headers["access-control-allow-origin"] == origin
        assert "x-request-id" in r.headers["access-control-expose-headers"].lower()
        r = c.options("/v1/query", headers={"Origin": "https://evil.example", "Access-Control-Request-Method": "POST"})
        body = problem(r, 400, "CORS_REJECTED")
        assert "origin" in body["detail"].lower()
        assert "access-control-allow-origin" not in c.get("/livez", headers={"Origin": "https://evil.example"}).headers


def test_no_cors_headers_by_default(empty_client):
    r = empty_client.get("/v1/sites", headers={"Origin": "https://dash.example"})
    assert r.status_code == 200 and "access-control-allow-origin" not in r.headers


def test_draining_answers_503_shutting_down_but_keeps_liveness(empty_client, problem):
    empty_client.app.state.drain.draining.set()
    try:
        for url in ("/v1/sites", "/readyz"):
            r = empty_client.get(url)
            problem(r, 503, "SHUTTING_DOWN")
            assert r.headers["retry-after"] == "1" and r.headers["connection"] == "close"
        problem(empty_client.post("/v1/query", json=QUERY), 503, "SHUTTING_DOWN")
        for url in ("/livez", "/healthz", "/metrics"):
            assert empty_client.get(url).status_code == 200, url
        assert 'route="/v1/sites",status="503"' in empty_client.get("/metrics").text
    finally:
        empty_client.app.state.drain.draining.clear()


def test_viewer_link_sets_the_cookie_and_redirects(make_settings, problem):
    from app.security import VIEWER_COOKIE, viewer_access

    app, c = _client(make_settings, read_keys=READ_KEY)
    with c:
        assert app.state.services.readiness.wait(30)
        app.state.services.viewer = type("V", (), {"port": 8731})()  # a viewer "running" on 8731
        problem(c.get("/v1/viewer-link"), 401, "UNAUTHORIZED")
        link = c.get("/v1/viewer-link", headers={"Authorization": f"Bearer {READ_KEY}"}).json()
        assert link["viewer_url"].endswith(":8731/") and "/viewer?token=" in link["url"]
        r = c.get(link["url"].replace("http://testserver", ""), follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"].endswith(":8731/")
        token = r.cookies[VIEWER_COOKIE]
        assert "httponly" in r.headers["set-cookie"].lower()
        assert viewer_access(app.state.settings)("/", {"Cookie": f"{VIEWER_COOKIE}={token}"})
        problem(c.get("/viewer?token=123.abc", follow_redirects=False), 403, "FORBIDDEN")
        app.state.services.viewer = None

"""Regression tests of the reliability defects of issue 12 (D1–D8, D10): each bad value is
refused with a 4xx problem where it enters, nothing a client sends reaches a 500, and a
handled error keeps the connection alive.

D8 (crash leftovers) is tested in ``test_recovery.py``; D9 (heatmap memory) with the heatmap.
"""

from __future__ import annotations

import base64
import copy
import http.client
import socket
import threading
import time

import pytest

NODES = "/v1/sites/sim-tiny/levels/L1/nodes"
EDGES = "/v1/sites/sim-tiny/levels/L1/edges"
HEATMAP = "/v1/sites/sim-tiny/levels/L1/heatmap"


def _q(tiny_query, **parts) -> dict:
    body = copy.deepcopy(tiny_query)
    body.update(parts)
    return body


# ---------------------------------------------------------------------- D1
@pytest.mark.parametrize("url", [NODES, EDGES])
@pytest.mark.parametrize("offset", [2**63, 2**63 - 1, 2**31])
def test_d1_huge_offset_is_400(tiny_client, problem, url, offset):
    p = problem(tiny_client.get(url, params={"offset": offset}), 400, "BAD_REQUEST")
    assert p["errors"][0]["pointer"] == "/query/offset"


@pytest.mark.parametrize("url", [NODES, EDGES])
def test_d1_largest_offset_is_an_empty_page(tiny_client, url):
    from app.api.routes.sites import MAX_OFFSET

    r = tiny_client.get(url, params={"offset": MAX_OFFSET, "limit": 5})
    assert r.status_code == 200, r.text
    assert r.json()["data"] == [] and r.json()["count"] > 0 and r.json()["offset"] == MAX_OFFSET


# ---------------------------------------------------------------------- D2 / D10 far starts
@pytest.mark.parametrize("x", [1e200, -1e155, 1.0000001e7, 1.7e308])
def test_d2_start_beyond_any_map_is_bad_pose(tiny_client, tiny_query, problem, x):
    start = {"position": {"x": x, "y": 20.0}, "yaw": 0.0}
    p = problem(tiny_client.post("/v1/query", json=_q(tiny_query, start=start)), 422, "BAD_POSE")
    assert p["errors"][0]["pointer"] == "/start/position/x"
    pose_start = {"pose": {"position": {"x": 1.0, "y": x, "z": 0.0}, "yaw": 0.0}}
    p = problem(tiny_client.post("/v1/query", json=_q(tiny_query, start=pose_start)), 422, "BAD_POSE")
    assert p["errors"][0]["pointer"] == "/start/pose/position/y"


@pytest.mark.parametrize("x", [1e3, 1e5, 9.99e6])
def test_d10_start_far_off_the_map_is_a_4xx(tiny_client, tiny_query, x):
    """Starts far outside the map but within the coordinate bound never reach a 500, even
    when the client lifts the off-map distance limit."""
    start = {"position": {"x": x, "y": 20.0}, "yaw": 0.0}
    for options in ({}, {"max_start_distance_m": 100_000}):
        r = tiny_client.post("/v1/query", json=_q(tiny_query, start=start, options=options))
        assert r.status_code in (200, 422), r.text
        if r.status_code == 422:
            assert r.json()["code"] == "START_OFF_MAP"


# ---------------------------------------------------------------------- D3
@pytest.mark.parametrize("value", [1e308, 1e30, 1000.5])
def test_d3_lambda_dist_has_an_upper_bound(tiny_client, tiny_query, problem, value):
    p = problem(tiny_client.post("/v1/query", json=_q(tiny_query, options={"lambda_dist": value})), 400,
                "BAD_REQUEST")
    assert p["errors"][0]["pointer"] == "/options/lambda_dist"


def test_d3_largest_lambda_dist_answers(tiny_client, tiny_query):
    r = tiny_client.post("/v1/query", json=_q(tiny_query, options={"lambda_dist": 1000}))
    assert r.status_code == 200, r.text


def test_options_seed_bounded(tiny_client, tiny_query, problem):
    problem(tiny_client.post("/v1/query", json=_q(tiny_query, options={"seed": 2**64})), 400, "BAD_REQUEST")
    assert tiny_client.post("/v1/query", json=_q(tiny_query, options={"seed": 2**32 - 1})).status_code == 200


# ---------------------------------------------------------------------- D4
@pytest.mark.parametrize("text", ["\udc00", "a bench \ud800", "\udfff\ud800"])
def test_d4_lone_surrogate_is_bad_goal(tiny_client, tiny_query, problem, text):
    import json

    raw = json.dumps(_q(tiny_query, goal={"text": text}))  # ASCII JSON with \\udc00 escapes
    r = tiny_client.post("/v1/query", content=raw, headers={"content-type": "application/json"})
    p = problem(r, 422, "BAD_GOAL")
    assert p["errors"][0]["pointer"] == "/goal/text" and "surrogate" in p["detail"]


def test_d4_surrogate_pairs_are_fine(tiny_client, tiny_query):
    r = tiny_client.post("/v1/query", json=_q(tiny_query, goal={"text": "a bench \U0001f6b2"}))
    assert r.status_code == 200, r.text


# ---------------------------------------------------------------------- D5
@pytest.mark.parametrize("height", ["1e40", "-1e40", "1e308", "nan", "inf", "10000.5"])
@pytest.mark.parametrize("fmt", ["json", "png"])
def test_d5_heatmap_height_out_of_range_is_400(tiny_client, problem, height, fmt):
    r = tiny_client.get(HEATMAP, params={"text": "a", "height": height, "format": fmt})
    p = problem(r, 400, "BAD_REQUEST")
    assert p["errors"][0]["pointer"] == "/query/height"
    assert "x-heatmap-range" not in r.headers


def test_d5_heatmap_at_the_height_bound_is_finite(tiny_client):
    import math

    r = tiny_client.get(HEATMAP, params={"text": "a", "height": 10_000, "max_cells": 64})
    assert r.status_code == 200, r.text
    d = r.json()
    assert all(math.isfinite(v) for row in d["sims"] for v in row) and math.isfinite(d["min"])
    png = tiny_client.get(HEATMAP, params={"text": "a", "height": -10_000, "max_cells": 64, "format": "png"})
    assert png.status_code == 200 and "nan" not in png.headers["x-heatmap-range"]


def test_d5_non_finite_field_output_is_refused(fresh_tiny_client, problem, monkeypatch):
    """Finite-output check before JSON/PNG: a grid with NaN (whatever caused it) is a 4xx, not
    a 200 carrying ``null`` or a ``nan`` header."""
    import numpy as np

    c = fresh_tiny_client
    lamp_map = c.app.state.services.registry.get("sim-tiny", "L1").map
    real = lamp_map.similarity_grid

    def with_nan(*a, **kw):
        hm = real(*a, **kw)
        hm.sims[0, 0] = np.nan
        return hm

    monkeypatch.setattr(lamp_map, "similarity_grid", with_nan)
    for fmt in ("json", "png"):
        r = c.get(HEATMAP, params={"text": "a shelf", "height": 1.0, "format": fmt, "max_cells": 64})
        problem(r, 400, "BAD_REQUEST")
        assert "x-heatmap-range" not in r.headers


# ---------------------------------------------------------------------- D6
@pytest.mark.parametrize("raw", [b"\xff\xfe", b"\xff", b"\xff\xfe\x00", b"\xc3\x28", b'{"path": "\xff"}'])
@pytest.mark.parametrize("method,url", [("PUT", "/v1/admin/maps/sim-tiny/L9"), ("POST", "/v1/admin/maps")])
def test_d6_non_utf8_admin_json_is_400(tiny_client, auth, problem, raw, method, url):
    r = tiny_client.request(method, url, content=raw, headers={**auth, "content-type": "application/json"})
    p = problem(r, 400, "BAD_REQUEST")
    assert "UTF-8" in p["detail"] or "JSON" in p["detail"]


@pytest.mark.parametrize("path", ["~\U000dca2a\u00ab^", "~nosuchuser/x", "~", "~/bundles"])
def test_admin_path_with_a_tilde_is_not_expanded(tiny_client, auth, problem, path):
    """Found by schema fuzzing: ``Path("~name").expanduser()`` raised (500). Paths are never
    expanded; these name nothing inside the data dir."""
    r = tiny_client.put("/v1/admin/maps/sim-tiny/L9", json={"path": path}, headers=auth)
    problem(r, 422, "PATH_NOT_ALLOWED")


def test_d6_non_utf8_query_body_is_400(tiny_client, problem):
    r = tiny_client.post("/v1/query", content=b"\xff\xfe{", headers={"content-type": "application/json"})
    problem(r, 400, "BAD_REQUEST")


# ---------------------------------------------------------------------- D7
class _Server:
    """The app under uvicorn on 127.0.0.1 in a thread (keep-alive needs a real HTTP server)."""

    def __init__(self, app) -> None:
        import uvicorn

        sock = socket.socket()
        sock.bind(("127.0.0.1", 0))
        self.port = sock.getsockname()[1]
        sock.close()
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning",
                                                    timeout_keep_alive=30))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self):
        self.thread.start()
        deadline = time.monotonic() + 60
        while not self.server.started:
            assert time.monotonic() < deadline, "uvicorn did not start"
            time.sleep(0.05)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(30)


@pytest.fixture
def live_server(make_settings):
    from app.main import create_app

    app = create_app(make_settings())

    @app.get("/_test/boom", include_in_schema=False)
    def boom():  # a bug in a route: an unexpected exception
        raise RuntimeError("simulated bug")

    @app.get("/_test/boom-async", include_in_schema=False)
    async def boom_async():
        raise KeyError("simulated bug")

    with _Server(app) as srv:
        assert app.state.services.readiness.wait(30)
        yield srv


def _same_connection(port: int, requests: list[tuple[str, str, bytes | None]]) -> list[tuple[int, str, bytes]]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    out, sock = [], None
    for method, path, body in requests:
        headers = {"content-type": "application/json"} if body is not None else {}
        conn.request(method, path, body=body, headers=headers)
        sock = sock or conn.sock
        assert conn.sock is sock, "the client had to open a new connection"
        r = conn.getresponse()
        out.append((r.status, r.getheader("connection") or "", r.read()))
    conn.close()
    return out


def test_d7_keep_alive_survives_handled_errors(live_server):
    """A 500 (a bug), a 4xx and a 404 in a row on one connection: each is a complete
    problem+json response and the next request on the same socket is answered."""
    import json

    reqs = [("GET", "/_test/boom", None), ("GET", "/livez", None), ("GET", "/_test/boom-async", None),
            ("GET", "/livez", None), ("GET", NODES + "?offset=9223372036854775808", None),
            ("POST", "/v1/query", b"{not json"), ("GET", "/nope", None), ("DELETE", "/v1/query", None),
            ("GET", "/livez", None)]
    res = _same_connection(live_server.port, reqs)
    statuses = [s for s, _, _ in res]
    assert statuses == [500, 200, 500, 200, 400, 400, 404, 405, 200]
    for status, connection, body in res:
        assert connection.lower() != "close"
        if status >= 400:
            p = json.loads(body)
            assert p["status"] == status and "Traceback" not in body.decode()
    assert json.loads(res[0][2])["code"] == "INTERNAL" and "simulated bug" not in res[0][2].decode()
    metrics = _same_connection(live_server.port, [("GET", "/metrics", None)])[0][2].decode()
    assert "lamp_unhandled_errors_total 2.0" in metrics  # the two bugs, counted for alerting


# ---------------------------------------------------------------------- D10
def test_d10_text_plain_json_is_415(tiny_client, tiny_query, problem):
    import json

    for ctype in ("text/plain", "application/x-www-form-urlencoded", "text/plain; charset=utf-8"):
        r = tiny_client.post("/v1/query", content=json.dumps(tiny_query), headers={"content-type": ctype})
        problem(r, 415, "UNSUPPORTED_MEDIA_TYPE")
    r = tiny_client.post("/v1/query", content=json.dumps(tiny_query),
                         headers={"content-type": "application/json; charset=utf-8"})
    assert r.status_code == 200, r.text


def test_d10_missing_start_and_missing_goal_follow_one_rule(tiny_client, tiny_query, problem):
    no_start = {k: v for k, v in tiny_query.items() if k != "start"}
    no_goal = {k: v for k, v in tiny_query.items() if k != "goal"}
    a = problem(tiny_client.post("/v1/query", json=no_start), 400, "BAD_REQUEST")
    b = problem(tiny_client.post("/v1/query", json=no_goal), 400, "BAD_REQUEST")
    assert a["errors"] == [{"pointer": "/start", "detail": "Field required"}]
    assert b["errors"] == [{"pointer": "/goal", "detail": "Field required"}]
    # A start that is present but malformed is still a BAD_POSE.
    problem(tiny_client.post("/v1/query", json=_q(tiny_query, start={"position": {"x": 1, "y": 2}})), 422,
            "BAD_POSE")


def test_d10_image_errors_name_no_python_object(fresh_tiny_client, tiny_bundle, clone, auth, problem):
    from lamp_core.encoders import register_encoder_family

    from test_service_admin import _FakeImageEncoder, _data, _query

    register_encoder_family("fakeimg", lambda enc_id, device: _FakeImageEncoder())
    c = fresh_tiny_client
    clone(tiny_bundle, _data(c) / "img12", meta={"site": "img12", "encoder": "fakeimg:test"})
    assert c.post("/v1/admin/maps", json={"path": "img12"}, headers=auth).status_code == 201
    for raw in (b"not an image", b"\x89PNG\r\n\x1a\n" + b"\x00" * 40, b"GIF89a" + b"\x00" * 10):
        body = {**_query("img12"), "goal": {"image": base64.b64encode(raw).decode()}}
        p = problem(c.post("/v1/query", json=body), 422, "BAD_GOAL")
        assert " at 0x" not in p["detail"] and "object" not in p["detail"], p["detail"]


@pytest.mark.parametrize("value", [0, 1, "true", "yes"])
def test_d10_node_scores_flag_is_a_json_boolean(tiny_client, tiny_query, problem, value):
    for key in ("return_node_scores", "fine"):
        p = problem(tiny_client.post("/v1/query", json=_q(tiny_query, options={key: value})), 400, "BAD_REQUEST")
        assert p["errors"][0]["pointer"] == f"/options/{key}"


@pytest.mark.parametrize("goal", [{}, {"text": "a", "embedding": [0.1] * 384}, {"text": None},
                                  {"text": "a", "image": "aGVsbG8="}])
def test_d10_exactly_one_goal(tiny_client, tiny_query, problem, goal):
    problem(tiny_client.post("/v1/query", json=_q(tiny_query, goal=goal)), 422, "BAD_GOAL")


def test_d10_spec_states_the_rules(tiny_client):
    spec = tiny_client.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]
    forms = [schemas[b["$ref"].rsplit("/", 1)[1]] for b in schemas["Goal"]["oneOf"]]
    assert len(forms) == 3 and {tuple(f["required"]) for f in forms} == {("text",), ("embedding",), ("image",)}
    assert all(f["additionalProperties"] is False and len(f["properties"]) == 1 for f in forms)
    assert schemas["TextGoal"]["properties"]["text"]["pattern"] == r"\S"
    opts = spec["components"]["schemas"]["QueryOptions"]["properties"]
    assert opts["return_node_scores"]["type"] == "boolean" and opts["lambda_dist"]["anyOf"][0]["maximum"] == 1000
    heat = {p["name"]: p for p in spec["paths"][HEATMAP.replace("sim-tiny", "{site_id}").replace("L1", "{level_name}")]
            ["get"]["parameters"]}
    assert heat["text"]["schema"]["pattern"] == r"\S"
    ready = spec["paths"]["/readyz"]["get"]["responses"]["503"]
    assert ready["content"]["application/problem+json"]["schema"] == {"$ref": "#/components/schemas/Problem"}
    assert "415" in spec["paths"]["/v1/query"]["post"]["responses"]


@pytest.mark.parametrize("method,path,allow", [
    ("PATCH", "/v1/admin/maps/sim-tiny/L1", "GET, PUT, DELETE"),
    ("PUT", "/v1/admin/maps", "GET, POST"),
    ("DELETE", "/v1/query", "POST"),
    ("POST", HEATMAP, "GET"),
])
def test_d10_405_allow_lists_every_method(tiny_client, problem, method, path, allow):
    r = tiny_client.request(method, path)
    problem(r, 405, "METHOD_NOT_ALLOWED")
    assert r.headers["allow"] == allow

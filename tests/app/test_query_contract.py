"""One query contract: ``lamp query`` prints the JSON ``POST /v1/query`` answers; Nav2-shaped
starts (PoseStamped) and the map-frame rule; starts off the map; the answer validates
against the service's response models."""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys

import pytest


def _same(a, b, path="") -> None:
    """Equal JSON documents: same keys, lengths, strings, ints and bools; floats equal to 1e-6
    (the CLI and the test service may run torch with different thread counts)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (path, sorted(set(a) ^ set(b or {})))
        for k in a:
            _same(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), (path, len(a), len(b) if isinstance(b, list) else b)
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{path}/{i}")
    elif isinstance(a, float) or isinstance(b, float):
        assert not isinstance(a, bool) and not isinstance(b, bool), path
        assert a == pytest.approx(b, rel=1e-6, abs=1e-6), (path, a, b)
    else:
        assert a == b, (path, a, b)


def _pose_stamped(body: dict, frame_id: str = "map") -> dict:
    start = body["start"]
    yaw = start["yaw"]
    return {"level_name": start["level_name"],
            "header": {"frame_id": frame_id, "stamp": {"sec": 1700000000, "nanosec": 0}},
            "pose": {"position": start["position"],
                     "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}}


def test_cli_prints_the_service_answer(tiny_client, tiny_query, tiny_bundle, comparable):
    """``lamp query BUNDLE --text T`` and ``POST /v1/query`` with the same goal and start on the
    same bundle give the same JSON document, apart from ids and timings."""
    body = copy.deepcopy(tiny_query)
    body["options"] = {"top_k": 3, "nav_path_spacing_m": 1.5}
    http = tiny_client.post("/v1/query", json=body)
    assert http.status_code == 200, http.text
    out = subprocess.run([sys.executable, "-m", "lamp_core.cli", "query", str(tiny_bundle),
                          "--text", body["goal"]["text"], "--start", json.dumps(body["start"]),
                          "--options", json.dumps(body["options"]), "--compact", "--threads", "1"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    cli = json.loads(out.stdout)
    assert cli["map_version"] is None and http.json()["map_version"] == 1  # the CLI serves no database
    drop = ("query_id", "timing_ms", "map_version")
    _same(comparable(cli, drop=drop), comparable(http.json(), drop=drop))
    assert set(cli["timing_ms"]) == set(http.json()["timing_ms"])


def test_cli_answer_validates_against_the_response_models(tiny_bundle, tiny_query):
    from app.schemas import QueryResponse
    from lamp_core.bundle import load_bundle
    from lamp_core.query import run_query

    d = run_query(load_bundle(tiny_bundle), {**tiny_query, "options": {"return_node_scores": True}})
    assert QueryResponse.model_validate(d).model_dump(mode="json") == json.loads(json.dumps(d))


def test_http_answer_validates_against_the_response_models(tiny_client, tiny_query):
    """The route sends ``lamp_core.query.answer``'s dict as it is (serialised once, not
    re-validated into ``QueryResponse`` at run time): it must be a valid ``QueryResponse``, field
    for field, with every option that adds or changes fields."""
    from app.schemas import QueryResponse

    for options in ({}, {"return_node_scores": True, "top_k": 4}, {"fine": True, "nav_path_spacing_m": 0.5}):
        r = tiny_client.post("/v1/query", json={**tiny_query, "options": options})
        assert r.status_code == 200 and r.headers["content-type"] == "application/json", r.text
        assert QueryResponse.model_validate(r.json()).model_dump(mode="json") == r.json(), options


def test_pose_stamped_start(tiny_client, tiny_query, problem, comparable):
    plain = tiny_client.post("/v1/query", json=tiny_query)
    stamped = tiny_client.post("/v1/query", json={**tiny_query, "start": _pose_stamped(tiny_query)})
    assert plain.status_code == stamped.status_code == 200, stamped.text
    assert comparable(plain.json()) == comparable(stamped.json())
    p = problem(tiny_client.post("/v1/query", json={**tiny_query, "start": _pose_stamped(tiny_query, "odom")}),
                422, "BAD_POSE")
    assert p["errors"][0]["pointer"] == "/start/header/frame_id"
    assert "'odom'" in p["detail"] and "'map'" in p["detail"]
    no_pose = {"level_name": "L1", "header": {"frame_id": "map"}}
    problem(tiny_client.post("/v1/query", json={**tiny_query, "start": no_pose}), 422, "BAD_POSE")


def test_start_off_the_map(tiny_client, tiny_query, problem):
    m = tiny_client.app.state.services.registry.get("sim-tiny", "L1").map
    lo, _ = m.bounds()
    near = {"level_name": "L1", "position": {"x": float(lo[0]) - 4, "y": float(lo[1]) - 4, "z": 0.0}, "yaw": 0.0}
    d = tiny_client.post("/v1/query", json={**tiny_query, "start": near}).json()
    assert 4 < d["start"]["distance_to_graph_m"] < 25
    far = {**near, "position": {"x": -500.0, "y": -500.0, "z": 0.0}}
    p = problem(tiny_client.post("/v1/query", json={**tiny_query, "start": far}), 422, "START_OFF_MAP")
    assert p["errors"][0]["pointer"] == "/start" and "from the driven graph" in p["detail"]
    problem(tiny_client.post("/v1/query", json={**tiny_query, "start": near,
                                                "options": {"max_start_distance_m": 2.0}}), 422, "START_OFF_MAP")
    assert 'lamp_queries_total{outcome="start_off_map"}' in tiny_client.get("/metrics").text


def test_start_off_map_limit_is_a_setting(served_app, tiny_cache, tmp_path, tiny_query, problem):
    client = served_app(tiny_cache, tmp_path / "data", max_start_distance_m=1.0)
    try:
        m = client.app.state.services.registry.get("sim-tiny", "L1").map
        lo, _ = m.bounds()
        near = {"level_name": "L1", "position": {"x": float(lo[0]) - 4, "y": float(lo[1]) - 4, "z": 0.0}, "yaw": 0.0}
        p = problem(client.post("/v1/query", json={**tiny_query, "start": near}), 422, "START_OFF_MAP")
        assert "limit 1 m" in p["detail"]
    finally:
        client.__exit__(None, None, None)


def test_found_threshold_is_a_query_option(tiny_client, tiny_query):
    """``options.found_threshold`` reaches the planner; ``found`` and ``confidence`` are top-level."""
    low = tiny_client.post("/v1/query", json={**tiny_query, "options": {"found_threshold": 0.0}}).json()
    high = tiny_client.post("/v1/query", json={**tiny_query, "options": {"found_threshold": 1.0}}).json()
    assert low["confidence"] == high["confidence"] and 0.0 <= low["confidence"] <= 1.0
    assert low["found"] is True and high["found"] is (high["confidence"] >= 1.0)

"""POST /v1/query on the tiny simulated site: response shape, agreement with the core
(oracle: LampMap directly), start/goal forms, and every client error code."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest


def _unit(q: dict) -> float:
    return math.sqrt(q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2)


def _map(client, site="sim-tiny", level="L1"):
    return client.app.state.services.registry.get(site, level).map


def test_query_response_shape(tiny_client, tiny_query):
    """``detail: full``: every field; the lean default is checked in test_lean_answer_by_default."""
    tiny_query = {**tiny_query, "options": {**tiny_query["options"], "detail": "full"}}
    r = tiny_client.post("/v1/query", json=tiny_query, headers={"X-Request-ID": "q-1"})
    assert r.status_code == 200, r.text
    assert r.headers["x-request-id"] == "q-1"
    d = r.json()
    assert d["site_id"] == "sim-tiny" and d["level_name"] == "L1" and d["frame_id"] == "map"
    assert len(d["query_id"]) == 32 and d["map_version"] == 1 and d["simulated"] is True
    g = d["goal"]
    assert g["level_name"] == "L1" and math.isfinite(g["yaw"]) and abs(_unit(g["pose"]["orientation"]) - 1) < 1e-6
    assert 0 < g["kappa"] and -1 <= g["score"] <= 1 and 0 <= g["mean_cosine"] <= 1
    # pose: REP 103 base_link at the level's ground height, heading yaw (rotation about z only);
    # camera_pose: the optical pose the map scored, same x-y.
    elev = _map(tiny_client).elevation
    bq, bp, cp_ = g["pose"]["orientation"], g["pose"]["position"], g["camera_pose"]["position"]
    assert (bp["x"], bp["y"]) == (cp_["x"], cp_["y"]) and bp["z"] == elev and cp_["z"] > elev
    assert abs(bq["x"]) < 1e-12 and abs(bq["y"]) < 1e-12
    assert abs(math.atan2(2 * bq["w"] * bq["z"], 1 - 2 * bq["z"] ** 2) - g["yaw"]) < 1e-6
    assert isinstance(d["found"], bool) and (d["confidence"] is None or 0 <= d["confidence"] <= 1)
    assert d["start"]["distance_to_graph_m"] >= 0 and d["start"]["pose"]["position"]["z"] == elev
    assert 1 <= len(d["candidates"]) <= tiny_query["options"]["top_k"]
    for c in d["candidates"]:
        assert c["level_name"] == "L1" and "yaw" in c and "node_id" in c and "kappa" in c
        assert c["pose"]["position"]["z"] == elev and "camera_pose" in c
    scores = [c["score"] for c in d["candidates"]]
    assert scores == sorted(scores, reverse=True)
    cp = d["coarse_path"]
    assert cp["nodes"] and cp["waypoints"] and cp["length_m"] >= 0
    assert [n["node_id"] for n in cp["nodes"]] == cp["node_ids"]
    assert all(n["level_name"] == "L1" and "yaw" in n for n in cp["nodes"] + cp["waypoints"])
    start = tiny_query["start"]["position"]
    w0 = cp["waypoints"][0]["pose"]["position"]
    assert (w0["x"], w0["y"]) == pytest.approx((start["x"], start["y"]))
    pts = np.array([[w["pose"]["position"][k] for k in "xyz"] for w in cp["waypoints"]])
    assert np.linalg.norm(np.diff(pts, axis=0), axis=1).sum() == pytest.approx(cp["length_m"], abs=1e-2)  # mm
    fp = d["fine_path"]
    assert fp["poses"] and fp["poses"][-1]["camera_pose"] == g["camera_pose"] and fp["length_m"] >= 0
    assert fp["poses"][-1]["pose"] == g["pose"]
    # The coarse path ends where the fine path starts: the graph's point nearest the goal, a few metres away.
    assert fp["poses"][0]["pose"]["position"] == cp["waypoints"][-1]["pose"]["position"]
    assert fp["length_m"] <= 2.0 + 2.0 + 1e-6  # the approach step (2 m) and the offset from the graph
    # nav_path: a nav_msgs/Path in the map frame ending at the goal's base pose; one leg.
    nav = d["nav_path"]
    assert nav["header"]["frame_id"] == "map" and set(nav["header"]["stamp"]) == {"sec", "nanosec"}
    assert nav["poses"][-1]["pose"] == g["pose"] and all(p["header"]["frame_id"] == "map" for p in nav["poses"])
    assert d["legs"] == [] and d["transitions"] == []  # one level: the top-level paths are the route
    assert d["detail"] == "full"
    assert set(d["timing_ms"]) == {"text_embed", "coarse", "fine", "total"}
    assert d["timing_ms"]["total"] >= d["timing_ms"]["coarse"] + d["timing_ms"]["fine"] - 1e-6
    assert d["node_scores"] is None
    assert d["scores"]["goal"] == g["score"]


def test_lean_answer_by_default(tiny_client, tiny_query):
    """The default answer is what a robot drives and a fleet decides on; ``full`` adds candidates,
    node poses and the unsimplified polylines; both describe the same route and goal."""
    lean = tiny_client.post("/v1/query", json=tiny_query).json()
    full = tiny_client.post("/v1/query", json={**tiny_query, "options": {**tiny_query["options"],
                                                                          "detail": "full"}}).json()
    assert lean["detail"] == "lean" and lean["candidates"] is None and lean["coarse_path"]["nodes"] is None
    assert full["candidates"] and full["coarse_path"]["nodes"]
    for k in ("goal", "found", "confidence", "start"):
        assert lean[k] == full[k]
    assert lean["coarse_path"]["node_ids"] == full["coarse_path"]["node_ids"]
    assert lean["coarse_path"]["length_m"] == full["coarse_path"]["length_m"]
    assert lean["nav_path"]["poses"] == full["nav_path"]["poses"]
    lw, fw = (np.array([[w["pose"]["position"][k] for k in "xy"] for w in a["coarse_path"]["waypoints"]])
              for a in (lean, full))
    assert len(lw) <= len(fw) and (lw[0] == fw[0]).all() and (lw[-1] == fw[-1]).all()
    # every dropped waypoint lies within the stated tolerance (0.25 m) of the simplified polyline
    for p in fw:
        a, b = lw[:-1], lw[1:]
        ab = b - a
        t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-18), 0, 1)
        assert np.linalg.norm(a + ab * t[:, None] - p, axis=1).min() <= 0.25 + 1e-3
    assert len(str(lean)) < len(str(full))
    for bad, ptr in (({"detail": "everything"}, "/options/detail"), ({"path_tolerance_m": 0}, "/options/path_tolerance_m")):
        r = tiny_client.post("/v1/query", json={**tiny_query, "options": bad})
        assert r.status_code == 400 and r.json()["code"] == "BAD_REQUEST", r.text
        assert r.json()["errors"][0]["pointer"] == ptr


def test_query_agrees_with_core(tiny_client, tiny_query):
    """The service's answer equals LampMap.query on the same goal embedding and start."""
    from lamp_core.encoders import get_encoder
    from lamp_core.geometry import camera_quat_from_yaw

    m = _map(tiny_client)
    body = copy.deepcopy(tiny_query)
    body["options"]["return_node_scores"] = True
    d = tiny_client.post("/v1/query", json=body).json()
    z = get_encoder(m.encoder_id).embed_text([body["goal"]["text"]])[0]
    p = body["start"]["position"]
    start = np.concatenate([[p["x"], p["y"], p["z"]], camera_quat_from_yaw(body["start"]["yaw"])])
    res = m.query(z, start, top_k=body["options"]["top_k"])
    sims = m.node_similarities(z)
    assert d["goal"]["node_id"] == res.goal_node
    # The coarse goal is at least as similar as the best node (it may lie on an edge between nodes).
    assert res.candidates[0].score >= float(sims.max()) - 1e-6
    assert d["coarse_path"]["node_ids"] == list(res.coarse_nodes)
    assert d["goal"]["score"] == pytest.approx(res.goal_score, abs=1e-5)
    gp = d["goal"]["camera_pose"]["position"]
    assert [gp["x"], gp["y"], gp["z"]] == pytest.approx(res.goal_pose[:3].tolist(), abs=1e-3)  # written to 1 mm
    # The answer's node scores are the core query's coarse scores (exact at the rows the query
    # re-ranked with the field, the int8 sketch's elsewhere: lamp_core/coarse_index.py) ...
    assert np.allclose(d["node_scores"], res.node_scores, atol=1e-5)
    # ... and node_similarities (the sketch with no re-rank) agrees within the sketch's error.
    assert np.abs(np.asarray(d["node_scores"]) - sims).max() <= 0.01
    assert len(d["node_scores"]) == len(m.graph.poses)


def test_fine_off_returns_coarse_goal(tiny_client, tiny_query):
    from lamp_core.encoders import get_encoder
    from lamp_core.geometry import camera_quat_from_yaw

    body = {**tiny_query, "options": {"top_k": 2, "fine": False, "approach_m": 0, "detail": "full"}}
    d = tiny_client.post("/v1/query", json=body).json()
    m = _map(tiny_client)
    z = get_encoder(m.encoder_id).embed_text([body["goal"]["text"]])[0]
    p = body["start"]["position"]
    start = np.concatenate([[p["x"], p["y"], p["z"]], camera_quat_from_yaw(body["start"]["yaw"])])
    res = m.query(z, start, top_k=2, fine=False, approach_m=0.0)
    gp = d["goal"]["camera_pose"]
    # Without the fine stage's search and approach step the goal is the coarse goal: a node, or a
    # support point on an edge.
    assert [gp["position"][k] for k in "xyz"] == pytest.approx(res.candidates[0].pose[:3].tolist(), abs=1e-3)  # 1 mm
    assert d["goal"]["score"] == pytest.approx(res.candidates[0].score, abs=1e-5)
    assert d["goal"]["score"] >= float(m.node_similarities(z).max()) - 1e-6
    # The coarse goal lies on the graph: the coarse path ends at it and the fine path is empty.
    first = d["fine_path"]["poses"][0]["camera_pose"]["position"]
    assert [first[k] for k in "xy"] == pytest.approx([gp["position"]["x"], gp["position"]["y"]], abs=1e-3)
    assert d["fine_path"]["length_m"] == pytest.approx(0.0, abs=1e-3)
    assert len(d["candidates"]) == 2


def test_start_forms_agree_and_alias(tiny_client, tiny_query):
    yaw = 0.7
    a = copy.deepcopy(tiny_query)
    a["start"]["yaw"] = yaw
    b = copy.deepcopy(tiny_query)
    pos = b["start"].pop("position")
    b["start"].pop("yaw")
    b["start"]["pose"] = {"position": pos, "orientation": {"x": 0, "y": 0, "z": math.sin(yaw / 2),
                                                           "w": math.cos(yaw / 2)}}
    ra = tiny_client.post("/v1/query", json=a).json()
    rb = tiny_client.post("/query", json=b).json()  # unversioned alias
    assert ra["goal"]["pose"] == rb["goal"]["pose"]
    assert ra["coarse_path"]["node_ids"] == rb["coarse_path"]["node_ids"]
    # start.pose may carry a yaw instead of a quaternion.
    d = copy.deepcopy(tiny_query)
    d["start"] = {"level_name": "L1", "pose": {"position": d["start"]["position"], "yaw": yaw}}
    assert tiny_client.post("/v1/query", json=d).json()["goal"]["pose"] == ra["goal"]["pose"]
    # The start level may be omitted on a one-level site.
    c = copy.deepcopy(tiny_query)
    c["start"].pop("level_name")
    assert tiny_client.post("/v1/query", json=c).json()["goal"]["pose"] == \
        tiny_client.post("/v1/query", json=tiny_query).json()["goal"]["pose"]


def test_embedding_goal_equals_text_goal(tiny_client, tiny_query):
    from lamp_core.encoders import get_encoder

    m = _map(tiny_client)
    z = get_encoder(m.encoder_id).embed_text([tiny_query["goal"]["text"]])[0]
    body = {**tiny_query, "goal": {"embedding": (3.0 * z).tolist()}}  # any scale: normalised
    d = tiny_client.post("/v1/query", json=body).json()
    t = tiny_client.post("/v1/query", json=tiny_query).json()
    assert d["goal"]["node_id"] == t["goal"]["node_id"]
    assert d["goal"]["score"] == pytest.approx(t["goal"]["score"], abs=1e-4)
    assert d["timing_ms"]["text_embed"] == 0.0


def test_different_goals_differ(tiny_client, tiny_query, tiny_demo):
    """Different object queries lead to different places (the service is not answering a constant)."""
    import json

    truth = json.loads((tiny_demo.bundles[0].parent.parent / "sim" / "truth.json").read_text())
    names = [o["queries"][0] for o in truth["objects"] if o.get("queries")][:4]
    goals = set()
    for text in names:
        d = tiny_client.post("/v1/query", json={**tiny_query, "goal": {"text": text}}).json()
        goals.add(d["goal"]["node_id"])
    assert len(goals) >= 2


# ---------------------------------------------------------------------- errors
def test_unknown_level(tiny_client, tiny_query, problem):
    body = copy.deepcopy(tiny_query)
    body["start"]["level_name"] = "L9"
    p = problem(tiny_client.post("/v1/query", json=body), 422, "UNKNOWN_LEVEL")
    assert "L1" in p["detail"] and p["errors"][0]["pointer"] == "/start/level_name"


@pytest.mark.parametrize("orientation,needle", [
    ({"x": 0, "y": 0, "z": 0, "w": 0}, "zero quaternion"),
    ({"x": 0, "y": 0, "z": 0, "w": 3}, "unit quaternion"),
])
def test_bad_quaternion(tiny_client, tiny_query, problem, orientation, needle):
    body = copy.deepcopy(tiny_query)
    pos = body["start"].pop("position")
    body["start"].pop("yaw")
    body["start"]["pose"] = {"position": pos, "orientation": orientation}
    p = problem(tiny_client.post("/v1/query", json=body), 422, "BAD_POSE")
    assert needle in p["detail"] and p["errors"][0]["pointer"] == "/start/pose/orientation"


def test_non_finite_pose(tiny_client, tiny_query, problem):
    import json

    body = copy.deepcopy(tiny_query)
    raw = json.dumps(body).replace('"yaw": 0.0', '"yaw": NaN')
    assert "NaN" in raw
    problem(tiny_client.post("/v1/query", content=raw, headers={"content-type": "application/json"}),
            422, "BAD_POSE")
    body["start"]["position"]["x"] = 1e999  # json.dumps writes Infinity
    raw = json.dumps(body)
    p = problem(tiny_client.post("/v1/query", content=raw, headers={"content-type": "application/json"}),
                422, "BAD_POSE")
    assert p["errors"][0]["pointer"] == "/start/position/x"


def test_odom_frame_refused(tiny_client, tiny_query, problem):
    body = copy.deepcopy(tiny_query)
    body["start"]["frame_id"] = "odom"
    p = problem(tiny_client.post("/v1/query", json=body), 422, "BAD_POSE")
    assert p["errors"][0]["pointer"] == "/start/frame_id"


def test_text_errors(tiny_client, tiny_query, problem):
    problem(tiny_client.post("/v1/query", json={**tiny_query, "goal": {"text": "   "}}), 422, "EMPTY_TEXT")
    p = problem(tiny_client.post("/v1/query", json={**tiny_query, "goal": {"text": "a" * 1001}}), 422,
                "TEXT_TOO_LONG")
    assert "1000" in p["detail"]


def test_goal_errors(tiny_client, tiny_query, problem):
    p = problem(tiny_client.post("/v1/query", json={**tiny_query, "goal": {"embedding": [0.1] * 17}}),
                422, "WRONG_DIMENSION")
    assert "384" in p["detail"] and p["errors"][0]["pointer"] == "/goal/embedding"
    problem(tiny_client.post("/v1/query", json={**tiny_query, "goal": {"embedding": [0.0] * 384}}), 422, "BAD_GOAL")
    problem(tiny_client.post("/v1/query", json={**tiny_query, "goal": {}}), 422, "BAD_GOAL")
    problem(tiny_client.post("/v1/query", json={**tiny_query, "goal": {"text": "a", "embedding": [1.0] * 384}}),
            422, "BAD_GOAL")
    p = problem(tiny_client.post("/v1/query", json={**tiny_query, "goal": {"image": "aGVsbG8="}}), 422,
                "GOAL_NOT_SUPPORTED")
    assert "text only" in p["detail"]


def test_option_errors(tiny_client, tiny_query, problem):
    p = problem(tiny_client.post("/v1/query", json={**tiny_query, "options": {"top_k": 51}}), 422, "BAD_OPTIONS")
    assert p["errors"][0]["pointer"] == "/options/top_k"
    problem(tiny_client.post("/v1/query", json={**tiny_query, "options": {"lambda_dist": -1}}), 400, "BAD_REQUEST")
    problem(tiny_client.post("/v1/query", json={**tiny_query, "options": {"frobnicate": 1}}), 400, "BAD_REQUEST")


def test_keyframe_options(tiny_client, tiny_query, tiny_bundle, problem):
    """``options.keyframes`` / ``keyframe_margin`` reach the planner: with the memory off, or outbid
    by a margin no cosine can pass, the goal is the field's; the map does have a keyframe memory."""
    from lamp_core.bundle import read_meta

    assert read_meta(tiny_bundle)["keyframes"]["count"] > 0

    def goal(options):
        r = tiny_client.post("/v1/query", json={**tiny_query, "options": options})
        assert r.status_code == 200, r.text
        return r.json()["goal"]["pose"]["position"]

    assert goal({"keyframes": False}) == goal({"keyframe_margin": 2.0})
    goal({"keyframes": True, "keyframe_margin": -0.5})  # accepted: the memory may win more often
    problem(tiny_client.post("/v1/query", json={**tiny_query, "options": {"keyframes": "no"}}), 400, "BAD_REQUEST")
    problem(tiny_client.post("/v1/query", json={**tiny_query, "options": {"keyframe_margin": 5}}), 400,
            "BAD_REQUEST")


def test_approach_option(tiny_client, tiny_query, problem):
    """``options.approach_m`` reaches the planner: the goal moves that far (floor plane) along its
    heading from the pose the target is seen from, and the fine path ends at it; bad values are 400."""
    def answer(options):
        r = tiny_client.post("/v1/query", json={**tiny_query, "options": options})
        assert r.status_code == 200, r.text
        return r.json()

    view, one = answer({"approach_m": 0}), answer({"approach_m": 1.0})
    p0, p1 = (np.array([a["goal"]["pose"]["position"][k] for k in "xy"]) for a in (view, one))
    yaw = view["goal"]["yaw"]
    assert one["goal"]["yaw"] == pytest.approx(yaw) and one["goal"]["score"] == pytest.approx(view["goal"]["score"])
    np.testing.assert_allclose(p1, p0 + np.array([np.cos(yaw), np.sin(yaw)]), atol=2e-3)  # poses written to 1 mm
    assert one["fine_path"]["poses"][-1]["pose"]["position"] == one["goal"]["pose"]["position"]
    problem(tiny_client.post("/v1/query", json={**tiny_query, "options": {"approach_m": -1}}), 400, "BAD_REQUEST")
    problem(tiny_client.post("/v1/query", json={**tiny_query, "options": {"approach_m": "far"}}), 400, "BAD_REQUEST")


def test_no_valid_route(fresh_tiny_client, tiny_bundle, tmp_path, clone, auth, problem):
    """A map whose graph has no edges cannot route between distinct nodes."""
    from lamp_core.graph import TopoGraph

    def no_edges(g: TopoGraph) -> TopoGraph:
        return TopoGraph(poses=g.poses, source_index=g.source_index, edges=np.zeros((0, 2), np.int64),
                         lengths=np.zeros(0), polylines=[], scores=g.scores, step=g.step)

    data = fresh_tiny_client.app.state.services.settings.resolved_data_dir
    clone(tiny_bundle, data / "split", meta={"site": "split"}, graph_fn=no_edges)
    r = fresh_tiny_client.post("/v1/admin/maps", json={"path": "split"}, headers=auth)
    assert r.status_code == 201, r.text
    m = _map(fresh_tiny_client, "split")
    body = {"site_id": "split", "goal": {"text": "a bench"}, "options": {"fine": False},
            "start": {"level_name": "L1", "position": {"x": 0, "y": 0, "z": 0}, "yaw": 0.0}}
    # Start at the node farthest from the goal node.
    from lamp_core.encoders import get_encoder

    goal = int(np.argmax(m.node_similarities(get_encoder(m.encoder_id).embed_text(["a bench"])[0])))
    far = int(np.argmax(np.linalg.norm(m.graph.poses[:, :2] - m.graph.poses[goal, :2], axis=1)))
    x, y, z = m.graph.poses[far, :3]
    body["start"]["position"] = {"x": float(x), "y": float(y), "z": float(z)}
    p = problem(fresh_tiny_client.post("/v1/query", json=body), 422, "NO_VALID_ROUTE")
    assert "route" in p["detail"]
    metrics = fresh_tiny_client.get("/metrics").text
    assert 'lamp_queries_total{outcome="no_valid_route"} 1.0' in metrics

"""The query contract (lamp_core.query): start forms, goal rules, via-point thinning, the
answer's frames, and nav_path as a real ROS 2 nav_msgs/Path (rosbags type store, CDR)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lamp_core.errors import QueryError
from lamp_core.geometry import camera_quat_from_yaw, yaw_from_base_quat
from lamp_core.query import (DEFAULT_NAV_PATH_SPACING_M, NAV_PATH_TOLERANCE_M, parse_start, resolve_goal, run_query,
                             via_points)


@pytest.fixture(scope="module")
def tiny_map(tiny_site):
    from lamp_core.bundle import load_bundle

    return load_bundle(tiny_site["bundle"])


@pytest.fixture(scope="module")
def request_on(tiny_site, tiny_map):
    """A request on the tiny site from its first ground-truth start."""
    x, y, z, yaw = (list(tiny_site["truth"]["starts"][0]) + [0.0] * 4)[:4]
    text = next(o["queries"][0] for o in tiny_site["truth"]["objects"] if o.get("queries"))
    return {"goal": {"text": text}, "start": {"position": {"x": x, "y": y, "z": z}, "yaw": yaw},
            "options": {"top_k": 3}}


def _err(fn, *a, **kw) -> QueryError:
    with pytest.raises(QueryError) as e:
        fn(*a, **kw)
    return e.value


# ---------------------------------------------------------------------- start
def test_start_forms_agree():
    yaw = 2.5
    pos = {"x": 12.0, "y": 9.0, "z": 0.0}
    base_q = {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}
    cq = camera_quat_from_yaw(yaw)
    forms = [
        {"position": pos, "yaw": yaw},
        {"pose": {"position": pos, "yaw": yaw}},
        {"pose": {"position": pos, "orientation": base_q}},
        {"pose": {"position": pos, "orientation": dict(zip("xyzw", map(float, cq)))}, "orientation_frame": "camera"},
        {"header": {"frame_id": "map", "stamp": {"sec": 1, "nanosec": 5}}, "pose": {"position": pos,
                                                                                     "orientation": base_q}},
    ]
    parsed = [parse_start(f) for f in forms]
    for p in parsed:
        np.testing.assert_allclose(p.pose, parsed[0].pose, atol=1e-9)
        assert p.yaw == pytest.approx(yaw)
    # The planner gets a level camera looking along the heading.
    np.testing.assert_allclose(parsed[0].pose[3:], cq, atol=1e-12)


@pytest.mark.parametrize("start,code,pointer", [
    ({"header": {"frame_id": "odom"}, "pose": {"position": {"x": 0, "y": 0}, "yaw": 0}}, "BAD_POSE",
     "/start/header/frame_id"),
    ({"frame_id": "base_link", "position": {"x": 0, "y": 0}, "yaw": 0}, "BAD_POSE", "/start/frame_id"),
    ({"header": {"frame_id": "map"}}, "BAD_POSE", "/start/pose"),
    ({"position": {"x": 0, "y": 0}}, "BAD_POSE", "/start/yaw"),
    ({"position": {"x": 0, "y": float("nan")}, "yaw": 0}, "BAD_POSE", "/start/position/y"),
    ({"pose": {"position": {"x": 0, "y": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 0}}}, "BAD_POSE",
     "/start/pose/orientation"),
    ({"pose": {"position": {"x": 0, "y": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 2}}}, "BAD_POSE",
     "/start/pose/orientation"),
    ({"position": {"x": 0, "y": 0}, "yaw": 0, "speed": 1}, "BAD_POSE", "/start/speed"),
    (None, "BAD_POSE", "/start"),
])
def test_start_errors_name_the_member(start, code, pointer):
    e = _err(parse_start, start)
    assert e.code == code and e.pointer == pointer, (e.code, e.pointer, str(e))


def test_odom_error_says_what_to_do():
    e = _err(parse_start, {"header": {"frame_id": "odom"}, "pose": {"position": {"x": 0, "y": 0}, "yaw": 0}})
    assert "'odom'" in str(e) and "'map'" in str(e)


# ---------------------------------------------------------------------- goal
def test_goal_rules(tiny_map):
    from lamp_core.encoders import get_encoder

    z = get_encoder(tiny_map.encoder_id).embed_text(["a bench"])[0]
    g = resolve_goal({"embedding": (7.0 * z).tolist()}, tiny_map)
    assert g.kind == "embedding" and np.linalg.norm(g.z) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(resolve_goal({"text": " a bench "}, tiny_map).z, g.z, atol=1e-6)
    assert _err(resolve_goal, {"embedding": [1.0] * 3}, tiny_map).code == "WRONG_DIMENSION"
    assert _err(resolve_goal, {"embedding": [0.0] * tiny_map.dim}, tiny_map).code == "BAD_GOAL"
    assert _err(resolve_goal, {"text": "  "}, tiny_map).code == "EMPTY_TEXT"
    e = _err(resolve_goal, {"text": "a" * 11}, tiny_map, max_text_length=10)
    assert e.code == "TEXT_TOO_LONG" and "10" in str(e)
    assert _err(resolve_goal, {"text": "a", "embedding": [1.0]}, tiny_map).code == "BAD_GOAL"
    assert _err(resolve_goal, {}, tiny_map).code == "BAD_GOAL"
    assert _err(resolve_goal, {"image": "aGVsbG8="}, tiny_map).code == "GOAL_NOT_SUPPORTED"


# ---------------------------------------------------------------------- via-points
def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = 0.0 if ab @ ab < 1e-18 else float(np.clip((p - a) @ ab / (ab @ ab), 0, 1))
    return float(np.linalg.norm(p - (a + t * ab)))


def test_via_points_spacing_and_tolerance():
    rng = np.random.default_rng(3)
    # A driven route: straight stretches with 90-degree turns, sampled every ~0.5 m with noise.
    corners = np.array([[0, 0], [30, 0], [30, 12], [5, 12], [5, 40]], dtype=float)
    pts = []
    for a, b in zip(corners[:-1], corners[1:]):
        n = int(np.linalg.norm(b - a) / 0.5)
        pts += [a + (b - a) * k / n for k in range(n)]
    pts.append(corners[-1])
    route = np.concatenate([np.array(pts), np.zeros((len(pts), 1))], 1)
    route[1:-1, :2] += rng.normal(0, 0.03, (len(route) - 2, 2))
    for spacing in (1.0, DEFAULT_NAV_PATH_SPACING_M, 5.0):
        v = via_points(route, spacing)
        chain = np.concatenate([route[:1], v])[:, :2]
        gaps = np.linalg.norm(np.diff(chain, axis=0), axis=1)
        assert gaps.max() <= spacing + 1e-9
        np.testing.assert_allclose(v[-1], route[-1])
        # Thinned, not resampled densely: about one via-point per spacing metres, plus corners.
        length = np.linalg.norm(np.diff(route[:, :2], axis=0), axis=1).sum()
        assert len(v) <= length / spacing + 2 * len(corners)
        # Every driven point stays within the tolerance of the thinned path (no corner cut).
        worst = max(min(_segment_distance(p, a, b) for a, b in zip(chain[:-1], chain[1:])) for p in route[:, :2])
        assert worst <= NAV_PATH_TOLERANCE_M + 1e-9


# ---------------------------------------------------------------------- the answer
def _yaw(q: dict) -> float:
    return float(yaw_from_base_quat(np.array([q["x"], q["y"], q["z"], q["w"]])))


def test_answer_frames_and_nav_path_as_ros2_message(tiny_map, request_on):
    """nav_path builds into nav_msgs/msg/Path with the ROS 2 type store and round-trips CDR; its
    orientations are base_link yaws along the path and z is the level's elevation."""
    from rosbags.typesys import Stores, get_typestore

    d = run_query(tiny_map, {**request_on, "options": {"top_k": 3, "nav_path_spacing_m": 2.0, "detail": "full"}})
    elev = tiny_map.elevation
    nav = d["nav_path"]
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types

    def header(h):
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](**h["stamp"]), frame_id=h["frame_id"])

    def pose(p):
        return T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](**p["position"]),
                                           orientation=T["geometry_msgs/msg/Quaternion"](**p["orientation"]))

    msg = T["nav_msgs/msg/Path"](header=header(nav["header"]),
                                 poses=[T["geometry_msgs/msg/PoseStamped"](header=header(p["header"]),
                                                                           pose=pose(p["pose"]))
                                        for p in nav["poses"]])
    raw = ts.serialize_cdr(msg, "nav_msgs/msg/Path")
    back = ts.deserialize_cdr(raw, "nav_msgs/msg/Path")
    assert back.header.frame_id == "map" and len(back.poses) == len(nav["poses"]) >= 2
    xyz = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in back.poses])
    q = np.array([[p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z, p.pose.orientation.w]
                  for p in back.poses])
    np.testing.assert_allclose(xyz[:, 2], elev)
    np.testing.assert_allclose(q[:, :2], 0.0, atol=1e-12)  # base_link: a rotation about z only
    yaws = np.array([_yaw(dict(zip("xyzw", r))) for r in q])
    start = np.array([d["start"]["pose"]["position"][k] for k in "xy"])
    chain = xyz[:, :2]  # heading i points from via-point i to i+1
    for i in range(len(xyz) - 1):
        step = chain[i + 1] - chain[i]
        assert abs(math.remainder(math.atan2(step[1], step[0]) - yaws[i], 2 * math.pi)) < 1e-6
    assert yaws[-1] == pytest.approx(d["goal"]["yaw"], abs=1e-5)
    assert back.poses[-1].pose.position.x == d["goal"]["pose"]["position"]["x"]
    gaps = np.linalg.norm(np.diff(np.concatenate([start[None], xyz[:, :2]]), axis=0), axis=1)
    assert gaps.max() <= 2.0 + 1e-9
    # Every robot pose is base_link at ground height; camera poses keep the camera's height.
    for item in [d["goal"], *d["candidates"], *d["coarse_path"]["nodes"], *d["fine_path"]["poses"]]:
        assert item["pose"]["position"]["z"] == elev and item["camera_pose"]["position"]["z"] > elev
        # quaternions and yaws are written to 1e-6 (ANGLE_DECIMALS)
        assert _yaw(item["pose"]["orientation"]) == pytest.approx(item["yaw"], abs=1e-5)
    assert all(w["pose"]["position"]["z"] == elev for w in d["coarse_path"]["waypoints"])
    assert d["legs"] == []  # one level: the top-level paths are the route, never repeated in legs


def test_spacing_is_per_query(tiny_map, request_on):
    fine = run_query(tiny_map, {**request_on, "options": {"top_k": 1, "nav_path_spacing_m": 0.5}})["nav_path"]
    coarse = run_query(tiny_map, {**request_on, "options": {"top_k": 1, "nav_path_spacing_m": 8.0}})["nav_path"]
    assert len(fine["poses"]) > len(coarse["poses"])
    assert fine["poses"][-1]["pose"] == coarse["poses"][-1]["pose"]
    e = _err(run_query, tiny_map, {**request_on, "options": {"nav_path_spacing_m": 0}})
    assert e.code == "BAD_OPTIONS" and e.pointer == "/options/nav_path_spacing_m"


def _driven_distance(lamp_map, xy) -> float:
    """Brute force: distance (floor plane) from ``xy`` to the nodes, every edge polyline segment and
    the kept traversal."""
    xy = np.asarray(xy, dtype=np.float64)
    best = np.linalg.norm(np.asarray(lamp_map.graph.poses)[:, :2] - xy, axis=1).min()
    for pl in lamp_map.graph.polylines:
        a, b = np.asarray(pl)[:-1, :2], np.asarray(pl)[1:, :2]
        ab = b - a
        t = np.clip(((xy - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-18), 0, 1)
        best = min(best, np.linalg.norm(a + ab * t[:, None] - xy, axis=1).min())
    if lamp_map.traversal is not None and len(lamp_map.traversal):
        best = min(best, np.linalg.norm(np.asarray(lamp_map.traversal)[:, :2] - xy, axis=1).min())
    return float(best)


def test_start_off_map(tiny_map, request_on):
    lo, _ = tiny_map.bounds()
    near = {"position": {"x": float(lo[0]) - 3.0, "y": float(lo[1]) - 3.0, "z": 0.0}, "yaw": 0.0}
    d = run_query(tiny_map, {**request_on, "start": near})
    expect = _driven_distance(tiny_map, [near["position"]["x"], near["position"]["y"]])
    assert d["start"]["distance_to_graph_m"] == pytest.approx(expect, abs=1e-3) and expect > 3.0  # mm-rounded
    far = {"position": {"x": float(lo[0]) - 100.0, "y": float(lo[1]), "z": 0.0}, "yaw": 0.0}
    e = _err(run_query, tiny_map, {**request_on, "start": far})
    assert e.code == "START_OFF_MAP" and e.pointer == "/start" and "25 m" in str(e)
    e = _err(run_query, tiny_map, {**request_on, "start": near, "options": {"max_start_distance_m": 1.0}})
    assert e.code == "START_OFF_MAP"
    assert _err(run_query, tiny_map, {**request_on, "start": {**near, "level_name": "B7"}}).code == "UNKNOWN_LEVEL"

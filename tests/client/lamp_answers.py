"""Hand-built answers in both shapes (see lamp_client.models), for the walker and node tests.

``shape2_multi()``: three legs L1 -> stairs -> L2 -> lift -> L3, the top-level paths null.
``shape2_one()``: one level, ``legs == []``, the route in the top-level paths.
``shape1(answer)``: the same route in answer shape 1 (legs always; top level = goal level's leg).
"""

from __future__ import annotations

import copy
import math

LEVELS = {"L1": 0.0, "L2": 4.0, "L3": 8.0}
HDR = {"frame_id": "map", "stamp": {"sec": 1700000000, "nanosec": 5}}


def pose(x, y, yaw, z=0.0):
    return {"position": {"x": x, "y": y, "z": z},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}


def nav_path(points, z):
    return {"header": HDR, "poses": [{"header": HDR, "pose": pose(x, y, a, z)} for x, y, a in points]}


def leg(level, points, goal=False):
    z = LEVELS[level]
    wps = [{"level_name": level, "pose": pose(x, y, a, z), "yaw": a} for x, y, a in points]
    fine = ({"level_name": level, "length_m": 1.0,
             "poses": [{**wps[-1], "camera_pose": pose(points[-1][0], points[-1][1], 0.0, z + 1.2)}]}
            if goal else None)
    return {"level_name": level, "elevation_m": z, "length_m": 10.0,
            "coarse_path": {"level_name": level, "node_ids": list(range(len(points))), "waypoints": wps,
                            "length_m": 9.0},
            "fine_path": fine, "nav_path": nav_path(points, z)}


def _base(level, start_level="L1"):
    z = LEVELS[level]
    return {"query_id": "q-1", "site_id": "building", "level_name": level, "frame_id": "map", "detail": "lean",
            "found": True, "confidence": 0.9,
            "start": {"level_name": start_level, "pose": pose(1.0, 1.0, 0.0, LEVELS[start_level]), "yaw": 0.0,
                      "node_id": 0, "distance_to_graph_m": 0.1},
            "goal": {"level_name": level, "pose": pose(20.0, 5.0, 1.0, z), "camera_pose": pose(20.0, 5.0, 0.0, z + 1.2),
                     "yaw": 1.0, "score": 0.4, "kappa": 12.0, "mean_cosine": 0.3, "node_id": 7},
            "candidates": None, "transitions": [], "level_scores": {"L1": 0.1, "L2": 0.2, "L3": 0.5},
            "site_version": 1, "scores": {}, "timing_ms": {"text_embed": 1, "coarse": 1, "fine": 1, "total": 3},
            "map_version": 1, "encoder": "sentence-transformers:all-MiniLM-L6-v2", "simulated": True,
            "node_scores": None}


def _transition(kind, tid, a, b, frm, to):
    return {"type": kind, "id": tid, "from_level": a, "to_level": b, "cost_m": 30.0,
            "from_pose": {"x": frm[0], "y": frm[1], "yaw": 0.0}, "to_pose": {"x": to[0], "y": to[1], "yaw": 0.0}}


def shape2_multi():
    a = _base("L3")
    a.update(coarse_path=None, fine_path=None, nav_path=None,
             legs=[leg("L1", [(1.0, 1.0, 0.0), (5.0, 1.0, 0.0), (8.0, 30.0, 1.5)]),
                   leg("L2", [(8.0, 30.0, 0.0), (8.0, 12.0, -1.5), (8.0, 8.0, -1.5)]),
                   leg("L3", [(8.0, 8.0, 0.0), (14.0, 8.0, 0.0), (20.0, 5.0, 1.0)], goal=True)],
             transitions=[_transition("stairs", "STAIRS-1", "L1", "L2", (8.0, 30.0), (8.0, 30.0)),
                          _transition("lift", "LIFT-1", "L2", "L3", (8.0, 8.0), (8.0, 8.0))])
    return a


def shape2_one():
    a = _base("L1")
    one = leg("L1", [(1.0, 1.0, 0.0), (10.0, 1.0, 0.0), (20.0, 5.0, 1.0)], goal=True)
    a.update(coarse_path=one["coarse_path"], fine_path=one["fine_path"], nav_path=one["nav_path"], legs=[],
             level_scores=None, site_version=None)
    return a


def shape1(answer):
    """Shape 1 of a shape-2 answer: legs always, the top level the goal level's leg, placed nodes."""
    a = copy.deepcopy(answer)
    for k in ("detail", "level_scores", "site_version"):
        a.pop(k, None)
    if not a["legs"]:
        a["legs"] = [{"level_name": a["level_name"], "elevation_m": 0.0, "coarse_path": a["coarse_path"],
                      "fine_path": a["fine_path"], "nav_path": a["nav_path"]}]
    last = a["legs"][-1]
    a.update(coarse_path=last["coarse_path"], fine_path=last["fine_path"], nav_path=last["nav_path"], candidates=[])
    for lg in a["legs"]:
        cp = lg["coarse_path"]
        cp["nodes"] = [{**w, "camera_pose": w["pose"], "node_id": i} for i, w in zip(cp.pop("node_ids"),
                                                                                    cp["waypoints"])]
    return a

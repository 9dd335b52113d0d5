"""JSON shapes shared by the CLI and the service (DESIGN.md §6): poses in ROS message shape."""

from __future__ import annotations

import uuid
from typing import Any

import numpy as np

from .geometry import yaw_from_camera_quat
from .planner import QueryResult


def pose_to_ros(pose: np.ndarray, level_name: str) -> dict[str, Any]:
    """``[7]`` T_world_camera (xyzw) -> ``{level_name, pose: {position, orientation}, yaw}``."""
    p = [float(x) for x in pose]
    return {
        "level_name": level_name,
        "pose": {"position": {"x": p[0], "y": p[1], "z": p[2]},
                 "orientation": {"x": p[3], "y": p[4], "z": p[5], "w": p[6]}},
        "yaw": float(yaw_from_camera_quat(np.asarray(pose[3:]))),
    }


def point_to_ros(p: np.ndarray) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def query_result_to_dict(res: QueryResult, lamp_map, *, query_id: str | None = None,
                         timing_extra: dict[str, float] | None = None,
                         include_node_scores: bool = False) -> dict[str, Any]:
    lvl = lamp_map.level
    g = lamp_map.graph
    goal = pose_to_ros(res.goal_pose, lvl)
    goal.update({"score": res.goal_score, "kappa": res.goal_kappa, "mean_cosine": res.goal_mean_cosine,
                 "node_id": int(res.goal_node)})
    timing = dict(timing_extra or {})
    timing.update({k: round(v, 3) for k, v in res.timing_ms.items()})
    timing["total"] = round(sum(timing.get(k, 0.0) for k in ("text_embed", "image_embed", "coarse", "fine")), 3)
    out: dict[str, Any] = {
        "query_id": query_id or uuid.uuid4().hex,
        "site_id": lamp_map.site,
        "level_name": lvl,
        "goal": goal,
        "candidates": [
            {**pose_to_ros(c.pose, lvl), "node_id": int(c.node), "score": c.score, "kappa": c.kappa}
            for c in res.candidates
        ],
        "coarse_path": {
            "nodes": [{"node_id": int(i), **pose_to_ros(g.poses[i], lvl)} for i in res.coarse_nodes],
            "waypoints": [point_to_ros(p) for p in res.coarse_waypoints],
            "length_m": res.coarse_length_m,
        },
        "fine_path": {"poses": [pose_to_ros(p, lvl) for p in res.fine_poses], "length_m": res.fine_length_m},
        "scores": {"best_node": float(res.node_scores[res.goal_node]),
                   "refined_goal": res.goal_score,
                   "node_min": float(res.node_scores.min()), "node_max": float(res.node_scores.max())},
        "timing_ms": timing,
        "simulated": lamp_map.simulated,
    }
    if include_node_scores:
        out["scores"]["node_similarities"] = [float(s) for s in res.node_scores]
    return out

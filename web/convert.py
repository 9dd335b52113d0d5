"""JSON <-> array conversions at the viewer boundary.

Query JSON is the answer of ``lamp_core.query.answer`` (the same for ``POST /v1/query``,
``lamp query`` and the viewer backend): poses in ROS message shape (``{"position": {x, y, z},
"orientation": {x, y, z, w}}``, scalar-last). ``pose`` of an answer item is the robot's
base_link pose at ground height; ``camera_pose`` is the optical pose the viewer draws as a
frustum. Arrays in ``lamp_core`` are ``[tx, ty, tz, qx, qy, qz, qw]``; viser wants ``wxyz``:
``xyzw_to_wxyz`` is the only place the order changes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lamp_core.errors import LampError
from lamp_core.ros import ros_pose


class ResponseError(LampError, ValueError):
    """A query response the viewer cannot draw (names the JSON pointer)."""

    code = "BAD_RESPONSE"


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """``[..., 4]`` scalar-last -> scalar-first (viser)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 3:4], q[..., :3]], -1)


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], -1)


def _num(d: Any, key: str, pointer: str) -> float:
    if not isinstance(d, dict) or key not in d:
        raise ResponseError(f"missing {pointer}/{key}", pointer=f"{pointer}/{key}")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise ResponseError(f"{pointer}/{key} = {v!r} is not a finite number", pointer=f"{pointer}/{key}")
    return float(v)


def point_from_json(p: Any, pointer: str = "") -> np.ndarray:
    """``{"x", "y", "z"}`` -> ``[3]``."""
    return np.array([_num(p, k, pointer) for k in ("x", "y", "z")])


def point_to_json(p: np.ndarray) -> dict:
    p = np.asarray(p, dtype=np.float64)
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def pose_from_json(pose: Any, pointer: str = "") -> np.ndarray:
    """ROS-shaped pose dict -> ``[7]`` (position, quaternion xyzw normalised)."""
    if not isinstance(pose, dict):
        raise ResponseError(f"{pointer or '/'} is not a pose object", pointer=pointer)
    t = point_from_json(pose.get("position"), f"{pointer}/position")
    q = np.array([_num(pose.get("orientation"), k, f"{pointer}/orientation") for k in "xyzw"])
    n = np.linalg.norm(q)
    if n < 1e-9:
        raise ResponseError(f"{pointer}/orientation is a zero quaternion", pointer=f"{pointer}/orientation")
    return np.concatenate([t, q / n])


def pose_to_json(pose: np.ndarray) -> dict:
    """``[7]`` -> ``{"position": {x, y, z}, "orientation": {x, y, z, w}}`` (``lamp_core.query.ros_pose``)."""
    p = np.asarray(pose, dtype=np.float64)
    return ros_pose(p[:3], p[3:])


def _member(item: Any, key: str, pointer: str) -> Any:
    if not isinstance(item, dict) or not isinstance(item.get(key), dict):
        raise ResponseError(f"missing {pointer}/{key}", pointer=f"{pointer}/{key}")
    return item[key]


def pose_of(item: Any, pointer: str = "") -> np.ndarray:
    """``[7]`` base_link pose of an answer item (``{level_name, pose, yaw, ...}``)."""
    return pose_from_json(_member(item, "pose", pointer), f"{pointer}/pose")


def camera_pose_of(item: Any, pointer: str = "") -> np.ndarray:
    """``[7]`` camera pose ``T_map_camera`` (OpenCV axes) of an answer item: goal, candidate,
    path node or fine-path pose (its ``camera_pose``)."""
    return pose_from_json(_member(item, "camera_pose", pointer), f"{pointer}/camera_pose")


def _positions(items: Any, pointer: str) -> np.ndarray:
    if not isinstance(items, list):
        raise ResponseError(f"{pointer} is not a list", pointer=pointer)
    if not items:
        return np.zeros((0, 3))
    return np.stack([point_from_json(_member(_member(it, "pose", f"{pointer}/{i}"), "position",
                                             f"{pointer}/{i}/pose"), f"{pointer}/{i}/pose/position")
                     for i, it in enumerate(items)])


def path_points(response: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(coarse [P, 3], fine [M, 3])`` positions (world, m, ground height) of an answer: its
    ``coarse_path.waypoints`` and ``fine_path.poses``; on a route over several levels (top-level
    paths null) those of its last leg, the goal's level."""
    src, ptr = response, ""
    legs = response.get("legs") if isinstance(response, dict) else None
    if isinstance(response, dict) and response.get("coarse_path") is None and legs:
        src, ptr = legs[-1], f"/legs/{len(legs) - 1}"
    coarse = _member(src, "coarse_path", ptr)
    fine = src.get("fine_path") or {}
    return (_positions(coarse.get("waypoints"), f"{ptr}/coarse_path/waypoints"),
            _positions(fine.get("poses"), f"{ptr}/fine_path/poses"))


def response_level(request: dict, response: dict) -> str | None:
    """Level a query's answer lies on: ``goal.level_name``, else the response's or the
    request's ``level_name``."""
    goal = response.get("goal") or {}
    if isinstance(goal, dict) and goal.get("level_name"):
        return str(goal["level_name"])
    if response.get("level_name"):
        return str(response["level_name"])
    start = (request or {}).get("start") or {}
    return str(start["level_name"]) if isinstance(start, dict) and start.get("level_name") else None


def response_site(request: dict, response: dict) -> str | None:
    s = response.get("site_id") or (request or {}).get("site_id")
    return str(s) if s else None

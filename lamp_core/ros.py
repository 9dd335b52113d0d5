"""ROS message shapes as plain JSON-ready dicts (rosbridge JSON), and the geometry of a path a robot
follows: ``geometry_msgs/Pose`` and ``PoseStamped``, ``nav_msgs/Path``, ``builtin_interfaces/Time``,
REP 103 ``base_link`` poses from headings, Ramer–Douglas–Peucker simplification and via-points.

numpy and the standard library only: no project module (the query answer, the client and the
viewer build on it).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

FRAME_ID = "map"
"""The only frame poses are given and answered in (REP 105)."""
DEFAULT_NAV_PATH_SPACING_M = 2.0
"""Longest gap (m) between consecutive via-points of ``nav_path``."""
NAV_PATH_TOLERANCE_M = 0.25
"""``nav_path`` stays within this distance (m) of the traversed route it thins."""
POSITION_DECIMALS = 3
"""Metres in answer poses are rounded to 1 mm, quaternion components and yaws to 1e-6: a robot
needs no more (Nav2's goal tolerances are centimetres), and full float repr doubles an answer's bytes."""
ANGLE_DECIMALS = 6


def ros_pose(position, quat) -> dict[str, Any]:
    """``[3]`` + ``[4]`` xyzw -> ``geometry_msgs/Pose`` dict (rounded: :data:`POSITION_DECIMALS`)."""
    p = [round(float(v), POSITION_DECIMALS) for v in position[:3]]
    q = [round(float(v), ANGLE_DECIMALS) for v in quat]
    return {"position": {"x": p[0], "y": p[1], "z": p[2]},
            "orientation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}}


def base_pose(position, yaw: float, elevation: float) -> dict[str, Any]:
    """A REP 103 ``base_link`` pose at ground height ``elevation`` with heading ``yaw``."""
    return base_poses([list(position)[:2]], [yaw], elevation)[0]


def base_poses(points, yaws, elevation: float) -> list[dict[str, Any]]:
    """REP 103 ``base_link`` poses at ground height ``elevation`` of ``points [P, >=2]`` with
    headings ``yaws [P]`` (the quaternion of ``geometry.base_quat_from_yaw``, written out; one numpy
    pass for the trigonometry, then plain dicts: a city route has thousands of waypoints)."""
    pts = np.asarray(points, dtype=np.float64).reshape(len(yaws), -1)[:, :2].round(POSITION_DECIMALS)
    h = 0.5 * np.asarray(yaws, dtype=np.float64).reshape(-1)
    z = round(float(elevation), POSITION_DECIMALS)
    sz, cw = np.sin(h).round(ANGLE_DECIMALS).tolist(), np.cos(h).round(ANGLE_DECIMALS).tolist()
    return [{"position": {"x": x, "y": y, "z": z}, "orientation": {"x": 0.0, "y": 0.0, "z": a, "w": b}}
            for x, y, a, b in zip(pts[:, 0].tolist(), pts[:, 1].tolist(), sz, cw)]


def waypoint_poses(points, yaws, level_name: str, elevation: float) -> list[dict[str, Any]]:
    """``coarse_path.waypoints``: ``{level_name, pose (base_link), yaw}`` of each of ``points [P, 3]``."""
    y = np.asarray(yaws, dtype=np.float64).reshape(-1)
    return [{"level_name": level_name, "pose": b, "yaw": h}
            for b, h in zip(base_poses(points, y, elevation), y.round(ANGLE_DECIMALS).tolist())]


def path_headings(points: np.ndarray, final_yaw: float | None = None) -> np.ndarray:
    """Heading (rad) of travel at each of ``points [P, >=2]``: towards the next distinct point;
    the last point (and trailing repeats) take ``final_yaw`` (default: the last heading). ``[P]``"""
    pts = np.asarray(points, dtype=np.float64)
    P = len(pts)
    if P == 0:
        return np.zeros(0)
    d = np.diff(pts[:, :2], axis=0)  # [P-1, 2]
    moving = np.linalg.norm(d, axis=1) >= 1e-6
    seg = np.arctan2(d[:, 1], d[:, 0])
    last = final_yaw if final_yaw is not None else (float(seg[moving][-1]) if moving.any() else 0.0)
    nxt = np.minimum.accumulate(np.where(moving, np.arange(P - 1), P - 1)[::-1])[::-1]  # next moving segment
    return np.append(np.append(seg, last)[nxt], last)


def simplify_polyline(points: np.ndarray, tolerance: float) -> np.ndarray:
    """Indices of the vertices kept by Ramer–Douglas–Peucker in the floor plane (the kept
    polyline stays within ``tolerance`` of every dropped vertex); first and last always kept.

    Every open span of one recursion depth is split at once (each interior point's distance to its
    span's chord in one array pass, the first farthest point of each span by a segmented maximum):
    the spans are the recursive algorithm's, with the same arithmetic, so the kept vertices are
    too, and a city route's thousands of points cost a few array passes instead of a Python step
    per kept vertex. Points must be finite."""
    P = len(points)
    if P <= 2:
        return np.arange(P)
    xy = np.asarray(points, dtype=np.float64)[:, :2]
    if not np.all(np.isfinite(xy)):
        raise ValueError("simplify_polyline: points must be finite")
    X, Y = xy[:, 0], xy[:, 1]
    keep = np.zeros(P, dtype=bool)
    keep[[0, -1]] = True
    A, B = np.array([0]), np.array([P - 1])  # spans (a, b) with interior points a+1..b-1
    while len(A):
        inner = B - A - 1
        first_of = np.cumsum(inner) - inner  # where each span's interior starts in the flat arrays
        own = np.repeat(np.arange(len(A)), inner)
        idx = np.arange(int(inner.sum())) - np.repeat(first_of, inner) + A[own] + 1
        a, b = A[own], B[own]
        sx, sy = X[b] - X[a], Y[b] - Y[a]
        L2 = sx * sx + sy * sy
        rx, ry = X[idx] - X[a], Y[idx] - Y[a]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.clip((rx * sx + ry * sy) / L2, 0.0, 1.0)
            d = np.where(L2 < 1e-18, np.hypot(rx, ry), np.hypot(rx - t * sx, ry - t * sy))
        mx = np.maximum.reduceat(d, first_of)
        hit = np.flatnonzero(d == np.repeat(mx, inner))
        far = idx[hit[np.unique(own[hit], return_index=True)[1]]]  # the first farthest point of each span
        split = mx > tolerance
        m = far[split]
        keep[m] = True
        A, B = np.concatenate([A[split], m]), np.concatenate([m, B[split]])
        wide = B - A > 1
        A, B = A[wide], B[wide]
    return np.flatnonzero(keep)


def via_points(points: np.ndarray, spacing_m: float, tolerance_m: float = NAV_PATH_TOLERANCE_M) -> np.ndarray:
    """Thin a dense route ``[P, 3]`` to via-points: RDP within ``tolerance_m`` (no corner is
    cut by more), then straight stretches split so no gap exceeds ``spacing_m``. The first
    point (where the robot is) is dropped; the last is kept. ``[V, 3]``."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return pts
    pts = pts[np.concatenate([[True], np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1) > 1e-6])]  # no repeats
    if len(pts) == 1:
        return pts
    corners = pts[simplify_polyline(pts, tolerance_m)]  # [C, 3]
    seg = np.diff(corners, axis=0)  # [C-1, 3]
    n = np.maximum(1, np.ceil(np.linalg.norm(seg[:, :2], axis=1) / spacing_m - 1e-9).astype(int))  # pieces
    i = np.repeat(np.arange(len(seg)), n)  # segment of each via-point
    k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n) + 1  # 1..n within its segment
    return corners[i] + seg[i] * (k / n[i])[:, None]


def ros_time(t: float) -> dict[str, int]:
    """``builtin_interfaces/Time`` ``{sec, nanosec}`` of a POSIX time."""
    sec = int(math.floor(t))
    return {"sec": sec, "nanosec": min(int(round((t - sec) * 1e9)), 999_999_999)}


def nav_path(route: np.ndarray, goal_position: np.ndarray, goal_yaw: float, elevation: float, *,
             spacing_m: float = DEFAULT_NAV_PATH_SPACING_M, stamp: dict[str, int] | None = None) -> dict[str, Any]:
    """``nav_msgs/Path`` (rosbridge JSON) along ``route [P, 3]`` (start first) to the goal:
    via-points at most ``spacing_m`` apart, base_link headings along the path, z at the level's
    ``elevation``; the last pose is the goal's base pose. The path's header has the answer's
    ``stamp``; each pose's is zero (tf2: the latest transform)."""
    pts = np.concatenate([np.asarray(route, dtype=np.float64).reshape(-1, 3), np.asarray(goal_position)[None, :3]])
    v = via_points(pts, spacing_m).round(POSITION_DECIMALS)  # [V, 3], the start itself dropped; headings
    # are those between the rounded points
    heads = path_headings(np.concatenate([pts[:1], v]), final_yaw=goal_yaw)[1:]  # [V]
    header = {"frame_id": FRAME_ID, "stamp": dict(stamp or ros_time(time.time()))}
    # Each pose's stamp is zero: "the latest transform" to tf2 (a planned path's poses are not
    # observations); the path's own header carries the answer's time.
    poses = [{"header": {"frame_id": FRAME_ID, "stamp": {"sec": 0, "nanosec": 0}}, "pose": b}
             for b in base_poses(v, heads, elevation)]
    return {"header": header, "poses": poses}

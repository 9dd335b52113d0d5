"""The query contract (DESIGN.md §6): one owner of goal resolution, start parsing and the
answer, so that ``lamp query``, ``POST /v1/query`` and the viewer speak the same JSON.

* :func:`resolve_goal` — ``{text | embedding | image}`` -> unit embedding ``[d]`` in the
  map's space (length and dimension rules);
* :func:`parse_start` — a start given as ``position`` + ``yaw``, a ``pose`` (quaternion in
  ``base_link`` or camera convention, or ``yaw``), or ``geometry_msgs/PoseStamped``-shaped
  ``{header: {frame_id, stamp?}, pose}``; anything not in the ``map`` frame is refused;
* :func:`answer` — a :class:`~lamp_core.planner.QueryResult` as a plain JSON-ready dict;
* :func:`run_query` — the three in order on one map (what every door calls).

Frames in the answer: every ``pose`` is a robot pose — REP 103 ``base_link`` (x forward,
z up) at the level's ground height (its elevation) with heading ``yaw``. Camera poses
(``T_map_camera``, OpenCV optical axes) are under ``camera_pose``. Everything is in the
``map`` frame (REP 105). ``nav_path`` is a ``nav_msgs/Path`` in rosbridge JSON (thinned to
via-points) for Nav2 ``FollowPath`` or the ``poses`` of ``NavigateThroughPoses``.

Errors are :class:`~lamp_core.errors.QueryError` with a stable ``code`` and the JSON
pointer of the offending input; the service maps them to RFC 9457 problems.
"""

from __future__ import annotations

import base64
import binascii
import io
import math
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import ConfigError, QueryError
from .geometry import camera_quat_from_yaw, canonicalize_quat, yaw_from_base_quat, yaw_from_camera_quat

FRAME_ID = "map"
"""The only frame poses are given and answered in (REP 105)."""
DEFAULT_MAX_TEXT_LENGTH = 1000
"""Longest accepted goal text (characters); the service's ``LAMP_MAX_TEXT_LENGTH``."""
DEFAULT_MAX_START_DISTANCE_M = 25.0
"""A start farther than this (m, in the floor plane) from everything the robot drove (the graph's
nodes and edge polylines, the kept traversal) is off the map."""
DEFAULT_NAV_PATH_SPACING_M = 2.0
"""Longest gap (m) between consecutive via-points of ``nav_path``."""
NAV_PATH_TOLERANCE_M = 0.25
"""``nav_path`` stays within this distance (m) of the traversed route it thins."""
MAX_IMAGE_PIXELS = 40_000_000
QUAT_NORM_TOLERANCE = 0.05
"""A start quaternion's norm may differ from 1 by this much (it is then normalised)."""
DEFAULT_PATH_TOLERANCE_M = 0.25
"""Lean answers simplify ``coarse_path`` waypoints and ``fine_path`` poses to within this distance
(m) of the full polyline (Ramer–Douglas–Peucker); ``options.path_tolerance_m``."""
DETAILS = ("lean", "full")
"""``options.detail``: ``lean`` (default) is what a robot drives and a fleet decides on; ``full`` adds
the candidates, the coarse path's node poses and the unsimplified polylines (the viewer asks for it)."""
POSITION_DECIMALS = 3
"""Metres in answer poses are rounded to 1 mm, quaternion components and yaws to 1e-6: a robot
needs no more (Nav2's goal tolerances are centimetres), and full float repr doubles an answer's bytes."""
ANGLE_DECIMALS = 6

ANSWER_OPTIONS = ("return_node_scores", "nav_path_spacing_m", "max_start_distance_m", "detail", "path_tolerance_m")
"""Query options the contract handles itself; every other option goes to the planner."""


# ---------------------------------------------------------------------- goal
@dataclass(frozen=True)
class GoalVector:
    z: np.ndarray  # [d] float32, unit
    kind: str  # "text" | "embedding" | "image"
    embed_ms: float


def check_text(text: Any, max_length: int = DEFAULT_MAX_TEXT_LENGTH, pointer: str = "/goal/text") -> str:
    """The goal text stripped; EMPTY_TEXT / TEXT_TOO_LONG / BAD_GOAL otherwise."""
    if not isinstance(text, str):
        raise QueryError(f"{pointer} must be a string, got {type(text).__name__}", code="BAD_GOAL", pointer=pointer)
    if not text.strip():
        raise QueryError("the goal text is empty", code="EMPTY_TEXT", pointer=pointer)
    if len(text) > max_length:
        raise QueryError(f"the goal text has {len(text)} characters; the limit is {max_length}",
                         code="TEXT_TOO_LONG", pointer=pointer)
    return text.strip()


def decode_image(data: str | bytes):
    """A goal image (raw bytes, base64 text or a ``data:`` URL) -> RGB ``PIL.Image``."""
    if isinstance(data, str):
        if data.startswith("data:") and "," in data:
            data = data.split(",", 1)[1]
        try:
            raw = base64.b64decode(data, validate=True)
        except (binascii.Error, ValueError):
            raise QueryError("goal.image is not valid base64", code="BAD_GOAL", pointer="/goal/image") from None
    elif isinstance(data, (bytes, bytearray)):
        raw = bytes(data)
    else:
        raise QueryError("goal.image must be base64 text", code="BAD_GOAL", pointer="/goal/image")
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(raw)) as im:
            if im.width * im.height > MAX_IMAGE_PIXELS:
                raise QueryError(f"goal.image is {im.width}x{im.height}: more than {MAX_IMAGE_PIXELS} pixels",
                                 code="BAD_GOAL", pointer="/goal/image")
            return im.convert("RGB")
    except UnidentifiedImageError:  # its message names a Python object (an address): say it plainly
        raise QueryError("goal.image is not a readable image (send PNG or JPEG)", code="BAD_GOAL",
                         pointer="/goal/image") from None
    except (OSError, Image.DecompressionBombError) as e:
        raise QueryError(f"goal.image is not a readable image: {e}", code="BAD_GOAL", pointer="/goal/image") from None


def resolve_goal(goal: Any, lamp_map, *, device: str = "cpu",
                 embed_text: Callable[[str], np.ndarray] | None = None,
                 max_text_length: int = DEFAULT_MAX_TEXT_LENGTH) -> GoalVector:
    """``goal`` = exactly one of ``{"text"}``, ``{"embedding"}`` (any scale, the map's dimension)
    or ``{"image"}`` (bytes or base64; maps whose encoder embeds images) -> unit ``[d]``.

    ``embed_text(text) -> [d]`` embeds with the map's encoder (the service passes its cache).
    """
    if not isinstance(goal, Mapping):
        raise QueryError("the goal must be an object with one of text, embedding or image", code="BAD_GOAL",
                         pointer="/goal")
    unknown = sorted(set(goal) - {"text", "embedding", "image"})
    if unknown:
        raise QueryError(f"unknown goal member(s) {unknown}", code="BAD_GOAL", pointer=f"/goal/{unknown[0]}")
    given = [k for k in ("text", "embedding", "image") if goal.get(k) is not None]
    if len(given) != 1:
        raise QueryError(f"the goal needs exactly one of text, embedding or image; got {', '.join(given) or 'none'}",
                         code="BAD_GOAL", pointer="/goal")
    kind = given[0]
    t0 = time.perf_counter()
    if kind == "text":
        text = check_text(goal["text"], max_text_length)
        if embed_text is None:
            from .encoders import get_encoder

            z = get_encoder(lamp_map.encoder_id, device=device).embed_text([text])[0]
        else:
            z = embed_text(text)
    elif kind == "embedding":
        z = goal["embedding"]
        if not isinstance(z, (list, tuple, np.ndarray)) or any(isinstance(v, (bool, str)) for v in z):
            raise QueryError("goal.embedding must be a list of numbers", code="BAD_GOAL", pointer="/goal/embedding")
    else:
        from .encoders import get_encoder

        enc = get_encoder(lamp_map.encoder_id, device=device)
        if not callable(getattr(enc, "embed_images", None)):
            raise QueryError(f"this map's encoder ({lamp_map.encoder_id}) embeds text only; send goal.text or "
                             f"goal.embedding", code="GOAL_NOT_SUPPORTED", pointer="/goal/image")
        z = enc.embed_images([decode_image(goal["image"])])[0]
    z = lamp_map.planner.check_goal(np.asarray(z, dtype=np.float32))  # WRONG_DIMENSION / BAD_GOAL; unit
    return GoalVector(z=z, kind=kind, embed_ms=(time.perf_counter() - t0) * 1e3)


# ---------------------------------------------------------------------- start
@dataclass(frozen=True)
class StartPose:
    """A parsed start: the planner's camera pose and the robot's heading."""

    pose: np.ndarray  # [7] T_map_camera (OpenCV axes, level camera), the map's convention
    yaw: float  # heading (rad, CCW from +x)
    level_name: str | None


def _number(v: Any, pointer: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise QueryError(f"{pointer} must be a number, got {v!r}", code="BAD_POSE", pointer=pointer)
    if not math.isfinite(v):
        raise QueryError(f"{pointer} is not finite ({v!r})", code="BAD_POSE", pointer=pointer)
    return float(v)


def _members(d: Any, pointer: str, allowed: set[str], required: tuple[str, ...] = ()) -> Mapping:
    if not isinstance(d, Mapping):
        raise QueryError(f"{pointer} must be an object", code="BAD_POSE", pointer=pointer)
    extra = sorted(set(d) - allowed)
    if extra:
        raise QueryError(f"{pointer}/{extra[0]}: unknown member (allowed: {', '.join(sorted(allowed))})",
                         code="BAD_POSE", pointer=f"{pointer}/{extra[0]}")
    for k in required:
        if d.get(k) is None:
            raise QueryError(f"{pointer}/{k} is missing", code="BAD_POSE", pointer=f"{pointer}/{k}")
    return d


def _position(p: Any, pointer: str) -> np.ndarray:
    p = _members(p, pointer, {"x", "y", "z"}, ("x", "y"))
    return np.array([_number(p["x"], f"{pointer}/x"), _number(p["y"], f"{pointer}/y"),
                     _number(p.get("z", 0.0), f"{pointer}/z")])


def _check_frame(frame_id: Any, pointer: str) -> None:
    if frame_id != FRAME_ID:
        raise QueryError(f"start frame_id is {frame_id!r}; send the pose in the '{FRAME_ID}' frame "
                         f"(REP 105: odom drifts; transform it with the robot's map -> odom estimate)",
                         code="BAD_POSE", pointer=pointer)


def parse_start(start: Any) -> StartPose:
    """Parse a start in any accepted form (module docstring) into a :class:`StartPose`.

    * ``{"position": {x, y, z?}, "yaw": rad}``;
    * ``{"pose": {"position", "orientation": {x, y, z, w}}}`` (``orientation_frame``
      ``"base_link"`` (default, REP 103) or ``"camera"`` (OpenCV optical)), or
      ``{"pose": {"position", "yaw"}}``;
    * ``geometry_msgs/PoseStamped``-shaped ``{"header": {"frame_id": "map", "stamp"?}, "pose": ...}``.

    Optional everywhere: ``level_name``, ``frame_id`` (must be ``"map"``). The camera pose is
    level (no pitch) with the start's heading, as the planner takes it.
    """
    s = _members(start, "/start", {"level_name", "frame_id", "header", "pose", "position", "yaw",
                                   "orientation_frame"})
    if s.get("frame_id") is not None:
        _check_frame(s["frame_id"], "/start/frame_id")
    if s.get("header") is not None:
        h = _members(s["header"], "/start/header", {"frame_id", "stamp", "seq"}, ("frame_id",))
        _check_frame(h["frame_id"], "/start/header/frame_id")
        if s.get("pose") is None:
            raise QueryError("a PoseStamped start needs 'pose' beside 'header'", code="BAD_POSE",
                             pointer="/start/pose")
    level = s.get("level_name")
    if level is not None and not isinstance(level, str):
        raise QueryError("/start/level_name must be a string", code="BAD_POSE", pointer="/start/level_name")
    frame = s.get("orientation_frame", "base_link")
    if frame not in ("base_link", "camera"):
        raise QueryError(f"/start/orientation_frame is {frame!r}; use 'base_link' or 'camera'", code="BAD_POSE",
                         pointer="/start/orientation_frame")
    if s.get("pose") is not None:
        if s.get("position") is not None or s.get("yaw") is not None:
            raise QueryError("give either 'pose' or 'position' + 'yaw', not both", code="BAD_POSE", pointer="/start")
        p = _members(s["pose"], "/start/pose", {"position", "orientation", "yaw"}, ("position",))
        t = _position(p["position"], "/start/pose/position")
        if (p.get("orientation") is None) == (p.get("yaw") is None):
            raise QueryError("/start/pose needs exactly one of 'orientation' (quaternion) or 'yaw' (rad)",
                             code="BAD_POSE", pointer="/start/pose")
        if p.get("orientation") is not None:
            o = _members(p["orientation"], "/start/pose/orientation", {"x", "y", "z", "w"}, ("x", "y", "z", "w"))
            q = np.array([_number(o[k], f"/start/pose/orientation/{k}") for k in "xyzw"])
            n = float(np.linalg.norm(q))
            if n < 1e-9:
                raise QueryError("start orientation is the zero quaternion", code="BAD_POSE",
                                 pointer="/start/pose/orientation")
            if abs(n - 1.0) > QUAT_NORM_TOLERANCE:
                raise QueryError(f"start orientation is not a unit quaternion (norm {n:.4g}, expected 1)",
                                 code="BAD_POSE", pointer="/start/pose/orientation")
            q = canonicalize_quat(q / n)
            yaw = float(yaw_from_base_quat(q) if frame == "base_link" else yaw_from_camera_quat(q))
        else:
            yaw = _number(p["yaw"], "/start/pose/yaw")
    else:
        if s.get("position") is None:
            raise QueryError("the start needs 'pose' (or 'position' + 'yaw')", code="BAD_POSE", pointer="/start")
        t = _position(s["position"], "/start/position")
        if s.get("yaw") is None:
            raise QueryError("'position' needs 'yaw' (rad); or send 'pose' with an orientation", code="BAD_POSE",
                             pointer="/start/yaw")
        yaw = _number(s["yaw"], "/start/yaw")
    return StartPose(pose=np.concatenate([t, camera_quat_from_yaw(yaw)]), yaw=float(math.remainder(yaw, 2 * math.pi)),
                     level_name=level)


def start_distance(lamp_map, start: StartPose) -> float:
    """Distance (m, in the floor plane) from the start to what the robot drove: the graph's nodes,
    its edge polylines and the traversal the map keeps (``Planner.distance_to_map``)."""
    if not len(lamp_map.graph.poses):
        return math.inf
    return lamp_map.planner.distance_to_map(start.pose[:3])


def check_start_on_map(lamp_map, start: StartPose, max_distance_m: float = DEFAULT_MAX_START_DISTANCE_M) -> float:
    """The start's distance to the driven graph; START_OFF_MAP when it exceeds ``max_distance_m``."""
    d = start_distance(lamp_map, start)
    if d > max_distance_m:
        lo, hi = lamp_map.bounds()
        raise QueryError(f"the start ({start.pose[0]:.2f}, {start.pose[1]:.2f}) is {d:.1f} m from the driven graph "
                         f"(nodes, edges and traversal) of level {lamp_map.level!r} (limit {max_distance_m:g} m, "
                         f"options.max_start_distance_m); the map spans x {lo[0]:.1f}..{hi[0]:.1f}, "
                         f"y {lo[1]:.1f}..{hi[1]:.1f}", code="START_OFF_MAP", pointer="/start")
    return d


# ---------------------------------------------------------------------- answer pieces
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


def camera_yaw(camera_pose: np.ndarray) -> float:
    return float(yaw_from_camera_quat(np.asarray(camera_pose, dtype=np.float64)[3:]))


def placed_all(camera_poses, level_name: str, elevation: float, yaws=None) -> list[dict[str, Any]]:
    """``{level_name, pose (base_link), camera_pose (optical), yaw}`` of each camera pose ``[N, 7]``
    (headings of the optical axes unless ``yaws [N]`` are given)."""
    c = np.asarray(camera_poses, dtype=np.float64).reshape(-1, 7)
    if not len(c):
        return []
    y = yaw_from_camera_quat(c[:, 3:]) if yaws is None else np.asarray(yaws, dtype=np.float64).reshape(-1)
    return [{"level_name": level_name, "pose": b, "camera_pose": ros_pose(p[:3], p[3:]), "yaw": h}
            for p, b, h in zip(c.tolist(), base_poses(c, y, elevation), y.round(ANGLE_DECIMALS).tolist())]


def placed(camera_pose, level_name: str, elevation: float, yaw: float | None = None) -> dict[str, Any]:
    """:func:`placed_all` of one camera pose ``[7]``."""
    return placed_all(camera_pose, level_name, elevation, None if yaw is None else [yaw])[0]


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
    polyline stays within ``tolerance`` of every dropped vertex); first and last always kept."""
    P = len(points)
    if P <= 2:
        return np.arange(P)
    keep = np.zeros(P, dtype=bool)
    keep[[0, -1]] = True
    stack = [(0, P - 1)]
    xy = np.asarray(points, dtype=np.float64)[:, :2]
    X, Y = xy[:, 0], xy[:, 1]
    while stack:
        a, b = stack.pop()
        if b <= a + 1:
            continue
        sx, sy = X[b] - X[a], Y[b] - Y[a]
        L2 = sx * sx + sy * sy
        rx, ry = X[a + 1:b] - X[a], Y[a + 1:b] - Y[a]
        if L2 < 1e-18:
            d = np.hypot(rx, ry)
        else:
            t = np.clip((rx * sx + ry * sy) / L2, 0.0, 1.0)
            d = np.hypot(rx - t * sx, ry - t * sy)
        i = int(np.argmax(d))
        if d[i] > tolerance:
            m = a + 1 + i
            keep[m] = True
            stack += [(a, m), (m, b)]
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


# ---------------------------------------------------------------------- answer
def level_paths(level_name: str, elevation: float, node_poses, nodes, waypoints, fine_poses, final_yaw: float,
                goal_base: dict[str, Any] | None, *, coarse_length_m: float, fine_length_m: float | None,
                detail: str = "lean", tolerance_m: float = DEFAULT_PATH_TOLERANCE_M,
                spacing_m: float = DEFAULT_NAV_PATH_SPACING_M, stamp: dict[str, int] | None = None
                ) -> dict[str, Any]:
    """``{coarse_path, fine_path, nav_path}`` of the route on one level: the driven ``waypoints [P, 3]``
    through graph ``nodes`` (poses ``node_poses [K, 7]``), then ``fine_poses [M, 7]`` (camera poses;
    none on a leg that ends at a lift) to the goal. ``final_yaw`` is the heading at the end (the goal's,
    or the door's); ``goal_base`` the goal's base pose (the nav path's last pose), else the end of
    the waypoints. Lean (default) simplifies waypoints and fine poses to ``tolerance_m`` and names
    the nodes by id; ``detail="full"`` keeps every point and adds the nodes' poses."""
    lv, elev = level_name, float(elevation)
    wp = np.asarray(waypoints, dtype=np.float64).reshape(-1, 3)
    fine = None if fine_poses is None else np.asarray(fine_poses, dtype=np.float64).reshape(-1, 7)
    has_fine = fine is not None and len(fine)
    full = detail == "full"
    arrive = camera_yaw(fine[0]) if has_fine else final_yaw
    wk = (wp if full or len(wp) < 3 else wp[simplify_polyline(wp, tolerance_m)]).round(POSITION_DECIMALS)
    coarse: dict[str, Any] = {"level_name": lv, "node_ids": [int(i) for i in nodes], "nodes": None}
    if full:
        coarse["nodes"] = [{"node_id": int(i), **p} for i, p in
                           zip(nodes, placed_all(np.asarray(node_poses, dtype=np.float64)[list(nodes)], lv, elev))]
    coarse["waypoints"] = waypoint_poses(wk, path_headings(wk, final_yaw=arrive), lv, elev)
    coarse["length_m"] = float(coarse_length_m)
    fine_out = None
    if fine is not None:
        fk = fine if full or len(fine) < 3 else fine[simplify_polyline(fine[:, :3], tolerance_m)]
        fine_out = {"level_name": lv, "poses": placed_all(fk, lv, elev), "length_m": float(fine_length_m or 0.0)}
    route = np.concatenate([wp, fine[:, :3]]) if has_fine else wp
    end = np.asarray(route[-1], dtype=np.float64)
    body = route if has_fine or goal_base is not None else (route[:-1] if len(route) > 1 else route)
    path = nav_path(body, end, final_yaw, elev, spacing_m=spacing_m, stamp=stamp)
    if goal_base is not None:
        path["poses"][-1]["pose"] = goal_base  # exactly the goal's base pose
    return {"coarse_path": coarse, "fine_path": fine_out, "nav_path": path}


def answer(res, lamp_map, start: StartPose, *, site_id: str | None = None, level_name: str | None = None,
           map_version: int | None = None, query_id: str | None = None, timing_ms: Mapping[str, float] | None = None,
           nav_path_spacing_m: float = DEFAULT_NAV_PATH_SPACING_M, start_distance_m: float | None = None,
           return_node_scores: bool = False, stamp: dict[str, int] | None = None, detail: str = "lean",
           path_tolerance_m: float = DEFAULT_PATH_TOLERANCE_M) -> dict[str, Any]:
    """The query answer (DESIGN.md §6) as a plain JSON-ready dict; see docs/api.md for every field.

    A one-level answer: the route is the top-level ``coarse_path``, ``fine_path`` and ``nav_path``;
    ``legs`` is empty (it never repeats them). ``detail`` is ``lean`` (default) or ``full``
    (:func:`level_paths`; ``full`` also lists the ``candidates``)."""
    lv = level_name or lamp_map.level
    elev = float(lamp_map.elevation)
    poses = np.asarray(lamp_map.graph.poses, dtype=np.float64)  # [K, 7]
    node_scores = np.asarray(res.node_scores, dtype=np.float64)  # [K]
    kappa_nodes = lamp_map.node_embeddings()[1]  # [K]
    goal_pose = np.asarray(res.goal_pose, dtype=np.float64)
    goal_yaw = float(res.goal_yaw)
    mc = getattr(res, "goal_mean_cosine", None)
    goal = {**placed_all(goal_pose, lv, elev, [goal_yaw])[0], "score": float(res.goal_score),
            "kappa": float(res.goal_kappa),
            "mean_cosine": float(mc) if mc is not None and math.isfinite(mc) else None,
            "node_id": int(res.goal_node)}
    candidates = None
    if detail == "full":
        cand_poses = placed_all([c.pose for c in res.candidates], lv, elev)
        candidates = [{"node_id": int(c.node), **p, "score": float(c.score), "kappa": float(c.kappa)}
                      for c, p in zip(res.candidates, cand_poses)]
    paths = level_paths(lv, elev, poses, res.coarse_nodes, res.coarse_waypoints, res.fine_poses, goal_yaw,
                        goal["pose"], coarse_length_m=res.coarse_length_m, fine_length_m=res.fine_length_m,
                        detail=detail, tolerance_m=path_tolerance_m, spacing_m=nav_path_spacing_m,
                        stamp=stamp)
    dist = start_distance(lamp_map, start) if start_distance_m is None else float(start_distance_m)
    sorted_scores = np.sort(node_scores)[::-1]
    best_node = float(node_scores[res.goal_node]) if len(node_scores) else 0.0
    scores = {
        "goal": float(res.goal_score),
        "best_node": best_node,
        "fine_gain": float(res.goal_score) - best_node,
        "margin": float(sorted_scores[0] - sorted_scores[1]) if len(sorted_scores) > 1 else 0.0,
        "node_mean": float(node_scores.mean()) if len(node_scores) else 0.0,
        "goal_node_kappa": float(kappa_nodes[res.goal_node]),
        "start_node_distance_m": float(np.linalg.norm(poses[res.start_node, :3] - start.pose[:3])),
        "path_length_m": float(res.coarse_length_m) + float(res.fine_length_m),
    }
    scores = {k: (v if math.isfinite(v) else 0.0) for k, v in scores.items()}
    confidence = getattr(res, "confidence", None)
    return {
        "query_id": query_id or uuid.uuid4().hex,
        "site_id": site_id or lamp_map.site,
        "level_name": lv,
        "frame_id": FRAME_ID,
        "detail": detail,
        "found": bool(getattr(res, "found", True)),
        "confidence": float(confidence) if confidence is not None else None,
        "start": {"level_name": lv, "pose": base_pose(start.pose[:3], start.yaw, elev),
                  "yaw": round(float(start.yaw), ANGLE_DECIMALS), "node_id": int(res.start_node),
                  "distance_to_graph_m": dist},
        "goal": goal,
        "candidates": candidates,
        **paths,
        "legs": [],  # one per level on a route over several levels (lamp_core.site); never a copy of the above
        "transitions": [],
        "level_scores": None,
        "site_version": None,
        "scores": scores,
        "timing_ms": dict(timing_ms or {k: float(v) for k, v in res.timing_ms.items()}),
        "map_version": map_version,
        "encoder": lamp_map.encoder_id,
        "simulated": bool(lamp_map.simulated),
        "node_scores": [float(v) for v in node_scores] if return_node_scores else None,
    }


def answer_options(opts: Mapping[str, Any]) -> dict[str, Any]:
    """The answer's own options (``detail``, ``path_tolerance_m``, ``nav_path_spacing_m``,
    ``return_node_scores``) checked, as :func:`answer` takes them."""
    detail = opts.get("detail") or "lean"
    if detail not in DETAILS:
        raise QueryError(f"options.detail = {detail!r}: use 'lean' or 'full'", code="BAD_OPTIONS",
                         pointer="/options/detail")
    return {"detail": detail,
            "path_tolerance_m": _option(opts, "path_tolerance_m", DEFAULT_PATH_TOLERANCE_M,
                                        "/options/path_tolerance_m"),
            "nav_path_spacing_m": _option(opts, "nav_path_spacing_m", DEFAULT_NAV_PATH_SPACING_M,
                                          "/options/nav_path_spacing_m"),
            "return_node_scores": bool(opts.get("return_node_scores", False))}


# ---------------------------------------------------------------------- one query
Plan = Callable[..., Any]
"""``plan(lamp_map, z [d], start_pose [7], **planner_options) -> QueryResult``."""


def plan_on_map(lamp_map, z: np.ndarray, start_pose: np.ndarray, **planner_options):
    """The one call into the map: the two-stage search (``LampMap.query``)."""
    return lamp_map.query(z, start_pose, **planner_options)


def check_bool_option(opts: Mapping, key: str) -> bool | None:
    """``options[key]`` when it is a boolean or absent; BAD_OPTIONS otherwise."""
    v = opts.get(key)
    if v is not None and not isinstance(v, bool):
        raise QueryError(f"options.{key} = {v!r}: must be true or false", code="BAD_OPTIONS",
                         pointer=f"/options/{key}")
    return v


def _option(opts: Mapping, key: str, default: float, pointer: str) -> float:
    v = opts.get(key)
    if v is None:
        return default
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise QueryError(f"options.{key} = {v!r}: must be a finite number > 0", code="BAD_OPTIONS", pointer=pointer)
    return float(v)


def run_query(lamp_map, request: Mapping[str, Any], *, level_name: str | None = None, site_id: str | None = None,
              map_version: int | None = None, device: str = "cpu",
              embed_text: Callable[[str], np.ndarray] | None = None,
              max_text_length: int = DEFAULT_MAX_TEXT_LENGTH,
              max_start_distance_m: float = DEFAULT_MAX_START_DISTANCE_M,
              plan: Plan = plan_on_map) -> dict[str, Any]:
    """Answer ``request`` (``{goal, start, options?}``, the body of ``POST /v1/query``; ``site_id``
    is the caller's business) on one level's map; returns :func:`answer`'s dict.

    ``max_start_distance_m`` is the default of ``options.max_start_distance_m``.
    """
    t0 = time.perf_counter()
    opts = dict(request.get("options") or {})
    lv = level_name or lamp_map.level
    start = parse_start(request.get("start"))
    if start.level_name is not None and start.level_name != lv:
        raise QueryError(f"this map is level {lv!r}, the start is on {start.level_name!r}", code="UNKNOWN_LEVEL",
                         pointer="/start/level_name")
    shape = answer_options(opts)
    limit = _option(opts, "max_start_distance_m", max_start_distance_m, "/options/max_start_distance_m")
    dist = check_start_on_map(lamp_map, start, limit)
    goal = resolve_goal(request.get("goal"), lamp_map, device=device, embed_text=embed_text,
                        max_text_length=max_text_length)
    check_bool_option(opts, "allow_stairs")  # a site option: one level has no stairs to allow
    planner_options = {k: v for k, v in opts.items()
                       if k not in ANSWER_OPTIONS and k != "allow_stairs" and v is not None}
    try:
        res = plan(lamp_map, goal.z, start.pose, **planner_options)
    except ConfigError as e:
        field = getattr(e, "pointer", None)
        raise QueryError(str(e), code="BAD_OPTIONS", pointer=f"/options/{field}" if field else "/options") from None
    timing = {"text_embed": goal.embed_ms if goal.kind == "text" else 0.0,
              "coarse": float(res.timing_ms.get("coarse", 0.0)), "fine": float(res.timing_ms.get("fine", 0.0)),
              "total": (time.perf_counter() - t0) * 1e3}
    return answer(res, lamp_map, start, site_id=site_id, level_name=lv, map_version=map_version, timing_ms=timing,
                  start_distance_m=dist, **shape)


def default_start(lamp_map) -> dict[str, Any]:
    """A start request at the map's first graph node (the CLI's default)."""
    p = np.asarray(lamp_map.graph.poses[0], dtype=np.float64)
    return {"position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}, "yaw": camera_yaw(p)}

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
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import ConfigError, QueryError
from .ros import (ANGLE_DECIMALS, DEFAULT_NAV_PATH_SPACING_M, FRAME_ID, NAV_PATH_TOLERANCE_M,  # noqa: F401
                  POSITION_DECIMALS, base_pose, base_poses, nav_path, path_headings, ros_pose, ros_time,
                  simplify_polyline, via_points, waypoint_poses)
from .geometry import camera_quat_from_yaw, canonicalize_quat, yaw_from_base_quat, yaw_from_camera_quat
from .site import Site, SiteQueryResult

if TYPE_CHECKING:  # pragma: no cover - a type only: loading a map pulls in torch
    from .lampmap import LampMap

DEFAULT_MAX_TEXT_LENGTH = 1000
"""Longest accepted goal text (characters); the service's ``LAMP_MAX_TEXT_LENGTH``."""
DEFAULT_MAX_START_DISTANCE_M = 25.0
"""A start farther than this (m, in the floor plane) from everything the robot drove (the graph's
nodes and edge polylines, the kept traversal) is off the map."""
MAX_IMAGE_PIXELS = 40_000_000
QUAT_NORM_TOLERANCE = 0.05
"""A start quaternion's norm may differ from 1 by this much (it is then normalised)."""
DEFAULT_PATH_TOLERANCE_M = 0.25
"""Lean answers simplify ``coarse_path`` waypoints and ``fine_path`` poses to within this distance
(m) of the full polyline (Ramer–Douglas–Peucker); ``options.path_tolerance_m``."""
DETAILS = ("lean", "full")
"""``options.detail``: ``lean`` (default) is what a robot drives and a fleet decides on; ``full`` adds
the candidates, the coarse path's node poses and the unsimplified polylines (the viewer asks for it)."""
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
        embed_images = getattr(enc, "embed_images", None)
        if not callable(embed_images):
            raise QueryError(f"this map's encoder ({lamp_map.encoder_id}) embeds text only; send goal.text or "
                             f"goal.embedding", code="GOAL_NOT_SUPPORTED", pointer="/goal/image")
        z = embed_images([decode_image(goal["image"])])[0]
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
    fp = fine if fine is not None else np.zeros((0, 7))
    has_fine = len(fp) > 0
    full = detail == "full"
    arrive = camera_yaw(fp[0]) if has_fine else final_yaw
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
    route = np.concatenate([wp, fp[:, :3]]) if has_fine else wp
    end = np.asarray(route[-1], dtype=np.float64)
    body = route if has_fine or goal_base is not None else (route[:-1] if len(route) > 1 else route)
    path = nav_path(body, end, final_yaw, elev, spacing_m=spacing_m, stamp=stamp)
    if goal_base is not None:
        path["poses"][-1]["pose"] = goal_base  # exactly the goal's base pose
    return {"coarse_path": coarse, "fine_path": fine_out, "nav_path": path}


def _level_answer(res, lamp_map, lv: str, *, detail: str, tolerance_m: float, spacing_m: float,
                  stamp: dict[str, int] | None) -> tuple[dict[str, Any], dict[str, Any], list | None]:
    """The goal level's part of an answer: ``(goal, paths, candidates)`` of ``res`` (a QueryResult)."""
    elev = float(lamp_map.elevation)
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
    paths = level_paths(lv, elev, lamp_map.graph.poses, res.coarse_nodes, res.coarse_waypoints, res.fine_poses,
                        goal_yaw, goal["pose"], coarse_length_m=res.coarse_length_m,
                        fine_length_m=res.fine_length_m, detail=detail, tolerance_m=tolerance_m,
                        spacing_m=spacing_m, stamp=stamp)
    return goal, paths, candidates


def _scores(res, lamp_map, start_xyz: np.ndarray, start_node: int, start_map) -> dict[str, float]:
    node_scores = np.asarray(res.node_scores, dtype=np.float64)  # [K]
    kappa_nodes = lamp_map.planner.node_kappa  # [K]
    sorted_scores = np.sort(node_scores)[::-1]
    best_node = float(node_scores[res.goal_node]) if len(node_scores) else 0.0
    scores = {
        "goal": float(res.goal_score),
        "best_node": best_node,
        "fine_gain": float(res.goal_score) - best_node,
        "margin": float(sorted_scores[0] - sorted_scores[1]) if len(sorted_scores) > 1 else 0.0,
        "node_mean": float(node_scores.mean()) if len(node_scores) else 0.0,
        "goal_node_kappa": float(kappa_nodes[res.goal_node]),
        "start_node_distance_m": float(np.linalg.norm(
            np.asarray(start_map.graph.poses[start_node, :3], dtype=np.float64) - start_xyz[:3])),
        "path_length_m": float(res.coarse_length_m) + float(res.fine_length_m),
    }
    return {k: (v if math.isfinite(v) else 0.0) for k, v in scores.items()}


def answer(site: Site, sres: SiteQueryResult, start: StartPose, *, site_version: int | None = None,
           map_versions: Mapping[str, int] | None = None, query_id: str | None = None,
           timing_ms: Mapping[str, float] | None = None, start_distance_m: float | None = None,
           nav_path_spacing_m: float = DEFAULT_NAV_PATH_SPACING_M, return_node_scores: bool = False,
           stamp: dict[str, int] | None = None, detail: str = "lean",
           path_tolerance_m: float = DEFAULT_PATH_TOLERANCE_M) -> dict[str, Any]:
    """The query answer (DESIGN.md §6) as a plain JSON-ready dict, every leg built here; see
    docs/api.md for every field.

    A route on one level: the top-level ``coarse_path``, ``fine_path`` and ``nav_path`` are the
    route and ``legs`` is empty (it never repeats them). A route over several levels: one leg per
    level driven, in order, with ``transitions`` between them; the top-level paths are null.
    ``detail`` is ``lean`` (default) or ``full`` (:func:`level_paths`; ``full`` also lists the
    ``candidates``). ``level_scores``, ``site_version`` and ``scores.route_cost_m`` come with a
    site file only.
    """
    res, glv = sres.result, sres.goal_level
    gmap = site.maps[glv]
    lv0 = sres.start_level
    across = len(sres.legs) > 1
    stamp = stamp or ros_time(time.time())
    goal, paths, candidates = _level_answer(res, gmap, glv, detail=detail, tolerance_m=path_tolerance_m,
                                            spacing_m=nav_path_spacing_m, stamp=stamp)
    if across:
        legs = []
        for k, leg in enumerate(sres.legs[:-1]):
            lp = level_paths(leg.level, site.elevation(leg.level), site.maps[leg.level].graph.poses, leg.nodes,
                             leg.waypoints, None, float(sres.transitions[k].from_pose.yaw), None,
                             coarse_length_m=leg.length_m, fine_length_m=None, detail=detail,
                             tolerance_m=path_tolerance_m, spacing_m=nav_path_spacing_m, stamp=stamp)
            legs.append({"level_name": leg.level, "elevation_m": site.elevation(leg.level), **lp,
                         "length_m": float(leg.length_m)})
        legs.append({"level_name": glv, "elevation_m": float(gmap.elevation), **paths,
                     "length_m": float(sres.legs[-1].length_m) + float(res.fine_length_m)})  # from the arrival door
        paths = {"coarse_path": None, "fine_path": None, "nav_path": None}
        s0 = sres.legs[0].nodes[0] if sres.legs[0].nodes else site.maps[lv0].planner.nearest_node(start.pose[:3])
    else:
        legs, s0 = [], int(res.start_node)
    m0 = site.maps[lv0]
    dist = start_distance(m0, start) if start_distance_m is None else float(start_distance_m)
    scores = _scores(res, gmap, start.pose, s0, m0)
    if across:
        scores["path_length_m"] = float(sum(lg["length_m"] for lg in legs))
    if site.from_file:
        scores["route_cost_m"] = float(sres.route_cost_m)
    confidence = getattr(res, "confidence", None)
    node_scores = np.asarray(res.node_scores, dtype=np.float64)
    return {
        "query_id": query_id or uuid.uuid4().hex,
        "site_id": site.site_id,
        "level_name": glv,
        "frame_id": FRAME_ID,
        "detail": detail,
        "found": bool(getattr(res, "found", True)),
        "confidence": float(confidence) if confidence is not None else None,
        "start": {"level_name": lv0, "pose": base_pose(start.pose[:3], start.yaw, site.elevation(lv0) if across
                                                       else float(m0.elevation)),
                  "yaw": round(float(start.yaw), ANGLE_DECIMALS), "node_id": int(s0), "distance_to_graph_m": dist},
        "goal": goal,
        "candidates": candidates,
        **paths,
        "legs": legs,
        "transitions": [t.to_dict() for t in sres.transitions],
        "level_scores": {k: float(v) for k, v in sres.level_scores.items()} if site.from_file else None,
        "site_version": site_version if site.from_file else None,
        "scores": scores,
        "timing_ms": dict(timing_ms or {k: float(v) for k, v in res.timing_ms.items()}),
        "map_version": (map_versions or {}).get(glv),
        "encoder": gmap.encoder_id,
        "simulated": bool(gmap.simulated),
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


def plan_on_map(lamp_map: "LampMap", z: np.ndarray, start_pose: np.ndarray, **planner_options: Any) -> Any:
    """The one call into the map: the two-stage search (``LampMap.query``)."""
    return lamp_map.query(z, start_pose, **planner_options)


@dataclass(frozen=True)
class QueryHooks:
    """What a caller lends the core for one query: how a goal text is embedded (the service's cache;
    default: the map's encoder) and how one level is searched (the service's batcher; default
    :func:`plan_on_map`)."""

    embed_text: Callable[[str], np.ndarray] | None = None
    plan: Plan = plan_on_map


def check_bool_option(opts: Mapping[str, Any], key: str) -> bool | None:
    """``options[key]`` when it is a boolean or absent; BAD_OPTIONS otherwise."""
    v = opts.get(key)
    if v is not None and not isinstance(v, bool):
        raise QueryError(f"options.{key} = {v!r}: must be true or false", code="BAD_OPTIONS",
                         pointer=f"/options/{key}")
    return v


def _option(opts: Mapping[str, Any], key: str, default: float, pointer: str) -> float:
    v = opts.get(key)
    if v is None:
        return default
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise QueryError(f"options.{key} = {v!r}: must be a finite number > 0", code="BAD_OPTIONS", pointer=pointer)
    return float(v)


SITE_OPTIONS = ("allow_stairs",)
"""Query options the site search takes itself (the rest go to the answer and the planner)."""


def run_query(target: Site | LampMap, request: Mapping[str, Any], *, hooks: QueryHooks | None = None,
              site_id: str | None = None, site_version: int | None = None,
              map_versions: Mapping[str, int] | None = None, device: str = "cpu",
              max_text_length: int = DEFAULT_MAX_TEXT_LENGTH,
              max_start_distance_m: float = DEFAULT_MAX_START_DISTANCE_M) -> dict[str, Any]:
    """Answer ``request`` (``{goal, start, options?}``, the body of ``POST /v1/query``) on ``target``:
    a :class:`~lamp_core.site.Site`, or one level's map (its one-level site, ``Site.single``). The
    one runner of the CLI, the service and the viewer; returns :func:`answer`'s dict.

    ``start.level_name`` is required when the site has several levels. ``max_start_distance_m`` is
    the default of ``options.max_start_distance_m``. ``site_id`` must name the target's site when
    given (the caller's check of what it looked up).
    """
    t0 = time.perf_counter()
    hooks = hooks or QueryHooks()
    site = target if isinstance(target, Site) else Site.single(target)
    if site_id is not None and site_id != site.site_id:
        raise QueryError(f"this map is of site {site.site_id!r}, not {site_id!r}", code="UNKNOWN_SITE")
    opts = dict(request.get("options") or {})
    start = parse_start(request.get("start"))
    lv0 = site.check_level(start.level_name)
    m0 = site.maps[lv0]
    shape = answer_options(opts)
    limit = _option(opts, "max_start_distance_m", max_start_distance_m, "/options/max_start_distance_m")
    dist = check_start_on_map(m0, start, limit)
    goal = resolve_goal(request.get("goal"), m0, device=device, embed_text=hooks.embed_text,
                        max_text_length=max_text_length)
    allow = check_bool_option(opts, "allow_stairs")
    planner_options = {k: v for k, v in opts.items()
                       if k not in ANSWER_OPTIONS and k not in SITE_OPTIONS and v is not None}
    try:
        sres = site.query(goal.z, start.pose, lv0, allow_stairs=allow, plan=hooks.plan, **planner_options)
    except ConfigError as e:
        field = getattr(e, "pointer", None)
        raise QueryError(str(e), code="BAD_OPTIONS", pointer=f"/options/{field}" if field else "/options") from None
    # "coarse" includes scoring the goal on every level and the joined-graph route.
    timing = {"text_embed": goal.embed_ms if goal.kind == "text" else 0.0,
              "coarse": float(sres.timing_ms.get("levels", 0.0) + sres.timing_ms.get("coarse", 0.0)),
              "fine": float(sres.timing_ms.get("fine", 0.0)),
              "total": (time.perf_counter() - t0) * 1e3}
    return answer(site, sres, start, site_version=site_version, map_versions=map_versions, timing_ms=timing,
                  start_distance_m=dist, **shape)


def default_start(lamp_map: "LampMap") -> dict[str, Any]:
    """A start request at the map's first graph node (the CLI's default)."""
    p = np.asarray(lamp_map.graph.poses[0], dtype=np.float64)
    return {"position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}, "yaw": camera_yaw(p)}

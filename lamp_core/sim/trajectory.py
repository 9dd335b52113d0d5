"""The robot's drive: the lawnmower route over the road centrelines, resampled with wander and
jitter (:func:`build_trajectory`), and the camera rig on it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..geometry import camera_quat_from_yaw, make_poses, wrap_angle
from .config import SimConfig
from .world import _rng_streams, build_world


@dataclass
class Trajectory:
    """Robot base poses, one per ``trajectory_step``."""

    positions: np.ndarray
    """``[S, 3]`` base positions at camera height (m)."""
    headings: np.ndarray
    """``[S]`` robot heading (rad), jitter included."""
    centreline: np.ndarray
    """``[S, 2]`` the same poses on the exact road centreline (no wander)."""
    road_headings: np.ndarray
    """``[S]`` direction of travel along the road (rad), no jitter."""
    length_m: float


def route_waypoints(cfg: SimConfig) -> np.ndarray:
    """``[W, 2]`` corners of the driven route along the road centrelines (start = end region)."""
    p = list(cfg.road_lines)
    k = len(p) - 1
    wps = [(p[0], p[0])]
    forward = True
    x_to = p[0]
    for j in range(k + 1):  # lawnmower over the east-west roads
        x_to = p[k] if forward else p[0]
        wps.append((x_to, p[j]))
        if j < k:
            wps.append((x_to, p[j + 1]))
        forward = not forward
    cols = p[::-1] if x_to == p[k] else p
    y = p[k]
    for i, x in enumerate(cols):  # lawnmower over the north-south roads
        y = p[0] if y == p[k] else p[k]
        wps.append((x, y))
        if i < k:
            wps.append((cols[i + 1], y))
    x = cols[-1]
    if (x, y) != (p[0], p[0]):  # back to the start along the perimeter roads
        if x != p[0] and y != p[0]:
            wps.append((p[k], p[0]))
        wps.append((p[0], p[0]))
    arr = np.array(wps, dtype=np.float64)
    keep = np.r_[True, np.any(np.abs(np.diff(arr, axis=0)) > 1e-9, axis=1)]
    return arr[keep]


def build_trajectory(cfg: SimConfig, rng: np.random.Generator | None = None,
                     waypoints: np.ndarray | None = None) -> Trajectory:
    """Resample the route every ``step_m`` and add lateral wander and heading jitter.
    ``waypoints [W, 2]``: drive these road-centreline corners instead of :func:`route_waypoints`
    (the update scenarios of :mod:`lamp_core.sim.scenario`)."""
    rng = _rng_streams(cfg.seed)["trajectory"] if rng is None else rng
    wps = route_waypoints(cfg) if waypoints is None else np.asarray(waypoints, dtype=np.float64)  # [W, 2]
    seg = np.diff(wps, axis=0)  # [W-1, 2]
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.r_[0.0, np.cumsum(seg_len)]
    total = float(cum[-1])
    s = np.arange(0.0, total + 1e-9, cfg.step_m)  # [S]
    si = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    u = (s - cum[si]) / seg_len[si]
    centre = wps[si] + u[:, None] * seg[si]  # [S, 2]
    road_heading = np.arctan2(seg[si, 1], seg[si, 0])
    normal = np.stack([-np.sin(road_heading), np.cos(road_heading)], axis=1)  # [S, 2] left of travel
    ph = rng.uniform(0, 2 * np.pi, size=2)
    w = cfg.wander_m * (0.6 * np.sin(2 * np.pi * s / 17.0 + ph[0]) + 0.4 * np.sin(2 * np.pi * s / 7.3 + ph[1]))
    xy = centre + w[:, None] * normal
    heading = wrap_angle(road_heading + np.deg2rad(cfg.heading_jitter_deg) * rng.standard_normal(len(s)))
    pos = np.concatenate([xy, np.full((len(s), 1), cfg.camera_height_m)], axis=1)
    return Trajectory(positions=pos, headings=np.asarray(heading), centreline=centre,
                      road_headings=road_heading, length_m=total)


def camera_rig(cfg: SimConfig, traj: Trajectory) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cameras of every step: ``poses [N, 7]`` (T_world_camera, xyzw), ``steps [N]``, ``yaws [N]``.

    Rows are step-major: row ``s·n_cameras + j`` is camera ``j`` of step ``s``.
    """
    S, n = len(traj.positions), cfg.n_cameras
    offsets = 2 * np.pi * np.arange(n) / n  # [n]
    yaws = wrap_angle(traj.headings[:, None] + offsets[None, :]).reshape(-1)  # [N]
    pos = np.repeat(traj.positions, n, axis=0)  # [N, 3]
    quats = camera_quat_from_yaw(yaws, np.deg2rad(cfg.camera_pitch_deg))  # [N, 4]
    steps = np.repeat(np.arange(S, dtype=np.int64), n)
    return make_poses(pos, quats), steps, np.asarray(yaws)


def plan_counts(cfg: SimConfig) -> dict[str, Any]:
    """Sizes of the site ``cfg`` describes, from the world and trajectory only (no embeddings)."""
    world = build_world(cfg)
    traj = build_trajectory(cfg)
    return {"size_m": cfg.size_m, "buildings": len(world.boxes), "objects": len(world.objects),
            "large": sum(o.size_class == "large" for o in world.objects),
            "small": sum(o.size_class == "small" for o in world.objects),
            "steps": len(traj.positions), "poses": len(traj.positions) * cfg.n_cameras,
            "route_m": traj.length_m}

"""The coarse stage's load-time caches of one level: the node poses turned to the rig's headings,
support points along the traversed edges with the field there, the keyframe memory's anchors, and
the optional splat grid of all of them (``PlannerConfig.coarse_splat_cell_m``). The
:class:`~lamp_core.planner.Planner` builds them once and scores them per query.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from .fine import _np_qmul, _np_yaw_quat
from .geometry import canonicalize_quat, yaw_from_camera_quat
from .gridmap import GridConfig, SplatGrid


def turned(poses: np.ndarray, dyaw: np.ndarray) -> np.ndarray:
    """``[K, 7]`` poses -> ``[K, H, 7]`` turned by each of ``dyaw [H]`` about world z."""
    h = len(dyaw)
    q = _np_qmul(np.repeat(_np_yaw_quat(dyaw)[None], len(poses), 0), np.repeat(poses[:, None, 3:], h, 1))
    out = np.repeat(poses[:, None, :], h, 1).copy()
    out[..., 3:] = canonicalize_quat(q)
    return out


def support_geometry(graph: Any, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points every ``spacing`` m along each edge polyline (ends excluded): ``(pos [S, 3], edge [S],
    arc [S])``; ``arc`` is the distance from the edge's ``u`` along its polyline."""
    pos, edge, arc = [], [], []
    if spacing > 0:
        for e, pl in enumerate(graph.polylines):
            seg = np.linalg.norm(np.diff(pl, axis=0), axis=1)
            cum = np.concatenate([[0.0], np.cumsum(seg)])
            L = cum[-1]
            a = np.arange(spacing, L - spacing / 2, spacing)
            if len(a) == 0:
                continue
            pos.append(np.stack([np.interp(a, cum, pl[:, k]) for k in range(3)], 1))
            edge.append(np.full(len(a), e))
            arc.append(a)
    if not pos:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros(0)
    return np.concatenate(pos), np.concatenate(edge).astype(np.int64), np.concatenate(arc)


def support_points(graph: Any, spacing: float, offsets: np.ndarray, field: Any, dim: int) -> tuple[np.ndarray, ...]:
    """:func:`support_geometry` and the field there: ``(pos [S, 3], edge [S], arc [S], mu [S, H, d],
    kappa [S, H], poses [S, H, 7])``, ``H = len(offsets)``."""
    h = len(offsets)
    sup_pos, sup_edge, sup_arc = support_geometry(graph, spacing)
    if not len(sup_pos):
        return (sup_pos, sup_edge, sup_arc, np.zeros((0, h, dim), np.float32), np.zeros((0, h), np.float32),
                np.zeros((0, h, 7)))
    # Orientation: that of the edge's first node (a heading a camera really looked along).
    q_u = graph.poses[graph.edges[sup_edge, 0], 3:]
    base = np.concatenate([sup_pos, q_u], 1)
    sup_poses = turned(base, offsets)
    mu, k = field.predict(sup_poses.reshape(-1, 7))
    return sup_pos, sup_edge, sup_arc, mu.reshape(len(base), h, dim), k.reshape(len(base), h), sup_poses


def keyframe_memory(keyframes: tuple[np.ndarray, np.ndarray] | None, dim: int, node_pos: np.ndarray,
                    sup_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(poses [M, 7], emb [M, d] float16, anchor [M])``: the coarse pose each keyframe is reached
    through (nearest in the floor plane; ``< K``: that node, else support point ``a - K``). The
    embeddings are held at the bundle's precision (fp16; :func:`keyframe_scores` scores them)."""
    if keyframes is None or not len(keyframes[0]):
        return np.zeros((0, 7)), np.zeros((0, dim), np.float16), np.zeros(0, dtype=np.int64)
    poses, emb = (np.asarray(a) for a in keyframes)
    if emb.ndim != 2 or emb.shape[1] != dim or poses.shape != (len(emb), 7):
        raise ValueError(f"keyframes must be poses [M, 7] and embeddings [M, {dim}], "
                         f"got {poses.shape} and {emb.shape}")
    kf_poses = np.asarray(poses, dtype=np.float64)
    anchors = np.concatenate([node_pos[:, :2], sup_pos[:, :2]], 0)
    return kf_poses, np.ascontiguousarray(emb, dtype=np.float16), \
        cKDTree(anchors).query(kf_poses[:, :2])[1].astype(np.int64)


def keyframe_scores(emb: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """Cosines ``[M, B]`` (or ``[M]``) of fp16 keyframe embeddings ``emb [M, d]`` (unit up to fp16
    rounding: each row is renormalised here) to unit goals ``Z [d, B]`` (or ``[d]``), in float32
    (through torch: numpy converts fp16 ~20x slower)."""
    e = torch.from_numpy(np.ascontiguousarray(emb)).float()
    s = e @ torch.from_numpy(np.ascontiguousarray(Z, np.float32))
    n = torch.linalg.vector_norm(e, dim=1).clamp_min(1e-12)
    return (s / (n if s.ndim == 1 else n[:, None])).numpy()


def splat_grid(cell_m: float, range_m: float, poses: np.ndarray, mu: np.ndarray, node_pos: np.ndarray,
               sup_pos: np.ndarray) -> SplatGrid | None:
    """The load-time splat grid of the coarse poses' field outputs ``poses [N, 7]``, ``mu [N, d]``
    (see ``PlannerConfig.coarse_splat_cell_m``); None when ``cell_m`` is 0."""
    if cell_m <= 0:
        return None
    lo, hi = node_pos.min(0) - range_m, node_pos.max(0) + range_m
    if len(sup_pos):
        lo, hi = np.minimum(lo, sup_pos.min(0) - range_m), np.maximum(hi, sup_pos.max(0) + range_m)
    gcfg = GridConfig(cell_m=cell_m, range_m=range_m, occlusion=False)
    return SplatGrid.build(poses[:, :3], yaw_from_camera_quat(poses[:, 3:]), mu, lo, hi, gcfg)


def splat_region(splat: SplatGrid, range_m: float, node_pos: np.ndarray, sup_pos: np.ndarray,
                 z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Masks ``([K] nodes, [S] support points)`` of the coarse poses within ``range_m`` of the goal's
    best splat cell (the nearest node alone when none is)."""
    tgt = splat.centres[int(np.argmax(splat.emb @ z))]
    dn = np.linalg.norm(node_pos[:, :2] - tgt, axis=1)
    ds = np.linalg.norm(sup_pos[:, :2] - tgt, axis=1) if len(sup_pos) else np.zeros(0)
    mn, ms = dn <= range_m, ds <= range_m
    if not mn.any() and not ms.any():
        mn[int(np.argmin(dn))] = True
    return mn, ms

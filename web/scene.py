"""Geometry for the scene, in plain numpy (no viser): segments, rays, heatmap layout."""

from __future__ import annotations

import math
import warnings
from typing import Sequence

import numpy as np


def path_segments(points: np.ndarray) -> np.ndarray:
    """Consecutive points ``[P, 3]`` -> line segments ``[P-1, 2, 3]``."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < 2:
        return np.zeros((0, 2, 3))
    return np.stack([p[:-1], p[1:]], 1)


def edge_segments(positions: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Straight segments ``[E, 2, 3]`` between node ``positions [N, 3]`` for ``edges [E, 2]``."""
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    p = np.asarray(positions, dtype=np.float64)
    return np.stack([p[e[:, 0]], p[e[:, 1]]], 1)


def polyline_segments(polylines: Sequence[np.ndarray]) -> np.ndarray:
    """All consecutive-point segments of a list of polylines ``[k_i, 3]`` -> ``[S, 2, 3]``,
    never joining the end of one polyline to the start of the next."""
    lines = [np.asarray(pl, dtype=np.float64).reshape(-1, 3) for pl in polylines]
    lines = [pl for pl in lines if len(pl) >= 2]
    if not lines:
        return np.zeros((0, 2, 3))
    pts = np.concatenate(lines, 0)  # [sum k, 3]
    lens = np.array([len(pl) for pl in lines])
    last = np.cumsum(lens) - 1  # index of each polyline's last point
    keep = np.ones(len(pts) - 1, dtype=bool)
    keep[last[:-1]] = False  # pair (last_i, first_{i+1}) joins two polylines
    i = np.nonzero(keep)[0]
    return np.stack([pts[i], pts[i + 1]], 1)


def count_polyline_segments(polylines: Sequence[np.ndarray]) -> int:
    return int(sum(max(len(pl) - 1, 0) for pl in polylines))


def ray_plane_z(origin: np.ndarray, direction: np.ndarray, z: float) -> np.ndarray | None:
    """Intersection ``[3]`` of the ray ``origin + t·direction`` (t > 0) with the plane at
    height ``z``; None if the ray is parallel to it or points away from it."""
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    if abs(d[2]) < 1e-9:
        return None
    t = (float(z) - o[2]) / d[2]
    if t <= 0:
        return None
    return o + t * d


def grid_step(values: np.ndarray) -> float:
    """Spacing of uniformly spaced cell centres (1.0 for a single cell)."""
    v = np.asarray(values, dtype=np.float64)
    return float(np.median(np.diff(v))) if len(v) > 1 else 1.0


def downsample_grid(xs: np.ndarray, ys: np.ndarray, sims: np.ndarray, max_cells: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coarsen ``sims [H, W]`` by an integer factor until ``H·W <= max_cells``: each new cell
    keeps the best (max) similarity of its block, so goal peaks survive. Returns new
    ``(xs [W'], ys [H'], sims [H', W'])`` with block-centre coordinates."""
    sims = np.asarray(sims, dtype=np.float32)
    H, W = sims.shape
    if H * W <= max_cells:
        return np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64), sims
    f = max(2, math.ceil(math.sqrt(H * W / max_cells)))
    while math.ceil(H / f) * math.ceil(W / f) > max_cells:
        f += 1
    Hp, Wp = math.ceil(H / f) * f, math.ceil(W / f) * f
    pad = np.full((Hp, Wp), np.nan, dtype=np.float32)
    pad[:H, :W] = sims
    blocks = pad.reshape(Hp // f, f, Wp // f, f)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN blocks stay NaN
        out = np.nanmax(blocks, axis=(1, 3))
    dx, dy = grid_step(xs), grid_step(ys)
    nxs = xs[0] - dx / 2 + (np.arange(Wp // f) + 0.5) * dx * f
    nys = ys[0] - dy / 2 + (np.arange(Hp // f) + 0.5) * dy * f
    return nxs, nys, out


def heatmap_layout(xs: np.ndarray, ys: np.ndarray, height: float) -> tuple[np.ndarray, float, float]:
    """Centre ``[3]`` and size (width along x, height along y, m) of the plane covering the
    cells whose centres are ``xs [W]``, ``ys [H]``, at world height ``height``."""
    dx, dy = grid_step(xs), grid_step(ys)
    w = float(xs[-1] - xs[0]) + dx
    h = float(ys[-1] - ys[0]) + dy
    centre = np.array([(xs[0] + xs[-1]) / 2, (ys[0] + ys[-1]) / 2, float(height)])
    return centre, w, h


def upsample_factor(shape: tuple[int, int], max_side: int, max_factor: int) -> int:
    """Integer factor for ``np.repeat`` so the image's longer side stays <= ``max_side``."""
    return int(max(1, min(max_factor, max_side // max(1, max(shape)))))


def level_extent(lo: np.ndarray, hi: np.ndarray) -> float:
    """Horizontal size (m) of a level's bounding box, at least 1 m."""
    span = np.asarray(hi, dtype=np.float64)[:2] - np.asarray(lo, dtype=np.float64)[:2]
    return float(max(1.0, np.max(span)))

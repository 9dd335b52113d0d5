"""Geometry for the scene, in plain numpy (no viser): segments, rays, heatmap layout."""

from __future__ import annotations

import math
import warnings
from typing import Any, Sequence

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


# ---------------------------------------------------------------------- floor plan
def block_downsample_plan(grid: np.ndarray, max_side: int) -> tuple[np.ndarray, int]:
    """Coarsen an occupancy ``grid [H, W]`` (0 free, 100 occupied, -1 unknown, row 0 at the
    origin) by an integer factor ``f`` until its longer side is ``<= max_side``. A block is
    occupied if any cell is, else free if any cell is, else unknown (walls never vanish).
    Returns ``(grid [ceil(H/f), ceil(W/f)], f)``."""
    g = np.asarray(grid)
    f = max(1, math.ceil(max(g.shape) / max(1, int(max_side))))
    if f == 1:
        return g, 1
    H, W = g.shape
    Hp, Wp = math.ceil(H / f) * f, math.ceil(W / f) * f
    pad = np.full((Hp, Wp), -1, dtype=np.int16)
    pad[:H, :W] = g
    blocks = pad.reshape(Hp // f, f, Wp // f, f)
    occ = (blocks >= 65).any(axis=(1, 3))
    free = (blocks == 0).any(axis=(1, 3))
    out = np.where(occ, 100, np.where(free, 0, -1)).astype(np.int8)
    return out, f


def plan_rgb(grid: np.ndarray, free_rgb, occupied_rgb, unknown_rgb) -> np.ndarray:
    """``grid [H, W]`` -> RGB ``[H, W, 3]`` uint8, row ``i`` = grid row ``i`` (viser's
    ``add_image`` puts image row 0 at the plane's -y edge, as grid row 0 is at the origin)."""
    g = np.asarray(grid)
    img = np.empty(g.shape + (3,), dtype=np.uint8)
    img[...] = np.asarray(unknown_rgb, dtype=np.uint8)
    img[g == 0] = free_rgb
    img[g >= 65] = occupied_rgb
    return img


def plan_layout(plan: Any, factor: int = 1) -> tuple[np.ndarray, float, float, float]:
    """``(centre_xy [2], width, height, yaw)`` of a FloorPlan's rectangle in the world (m, rad);
    ``factor``: the block size of a downsampled image (its extent grows to whole blocks)."""
    h, w = plan.grid.shape
    hb, wb = math.ceil(h / factor) * factor, math.ceil(w / factor) * factor
    width, height = wb * plan.resolution, hb * plan.resolution
    yaw = float(plan.origin[2])
    c, s = math.cos(yaw), math.sin(yaw)
    centre = np.array(plan.origin[:2]) + np.array([[c, -s], [s, c]]) @ np.array([width / 2, height / 2])
    return centre, width, height, yaw


def traversed_grid(points_xy: np.ndarray, lo: np.ndarray, hi: np.ndarray, resolution: float,
                   radius: float) -> tuple[np.ndarray, tuple[float, float]]:
    """Cells within ``radius`` of any of ``points_xy [T, 2]`` as free (0), others unknown (-1),
    on a grid over ``[lo, hi]`` grown by ``radius``. Returns ``(grid [H, W], origin_xy)``: the
    traversed area drawn when a level has no floor plan."""
    from scipy.spatial import cKDTree

    o = np.asarray(lo, dtype=np.float64)[:2] - radius
    top = np.asarray(hi, dtype=np.float64)[:2] + radius
    w, h = (max(1, int(math.ceil(v))) for v in (top - o) / resolution)
    grid = np.full((h, w), -1, dtype=np.int8)
    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    if len(pts):
        xs = o[0] + (np.arange(w) + 0.5) * resolution
        ys = o[1] + (np.arange(h) + 0.5) * resolution
        X, Y = np.meshgrid(xs, ys)
        d, _ = cKDTree(pts).query(np.stack([X.ravel(), Y.ravel()], 1), distance_upper_bound=radius)
        grid[(d <= radius).reshape(h, w)] = 0
    return grid, (float(o[0]), float(o[1]))


def densify_polylines(polylines: Sequence[np.ndarray], step: float) -> np.ndarray:
    """Points ``[P, 3]`` along every polyline, at most ``step`` apart."""
    out = []
    for pl in polylines:
        p = np.asarray(pl, dtype=np.float64).reshape(-1, 3)
        if len(p) == 0:
            continue
        out.append(p[:1])
        for a, b in zip(p[:-1], p[1:]):
            n = max(1, int(math.ceil(np.linalg.norm(b[:2] - a[:2]) / step)))
            t = (np.arange(1, n + 1) / n)[:, None]
            out.append(a + t * (b - a))
    return np.concatenate(out, 0) if out else np.zeros((0, 3))


def heatmap_mask(xs: np.ndarray, ys: np.ndarray, *, plan: Any = None, visited_xy: np.ndarray | None = None,
                 radius: float = 0.0) -> np.ndarray:
    """``[H, W]`` bool over the heatmap cells ``xs [W]`` x ``ys [H]`` (centres, world): True
    where the field means something — on a free cell of ``plan`` (a FloorPlan), or within
    ``radius`` m of a visited position ``visited_xy [T, 2]``. With neither, every cell."""
    X, Y = np.meshgrid(np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64))
    pts = np.stack([X.ravel(), Y.ravel()], 1)
    if plan is None and visited_xy is None:
        return np.ones(X.shape, dtype=bool)
    mask = np.zeros(len(pts), dtype=bool)
    if plan is not None:
        mask |= plan.is_free(pts)
    if visited_xy is not None and len(visited_xy) and radius > 0:
        from scipy.spatial import cKDTree

        d, _ = cKDTree(np.asarray(visited_xy, dtype=np.float64)[:, :2]).query(pts, distance_upper_bound=radius)
        mask |= d <= radius
    return mask.reshape(X.shape)


# ---------------------------------------------------------------------- camera
def fit_camera(points: np.ndarray, fov: float, aspect: float, *, top_down: bool = False,
               elevation_deg: float = 55.0, min_radius: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Camera ``(position [3], look_at [3])`` that shows every one of ``points [N, 3]``
    (scene coordinates) with a vertical field of view ``fov`` (rad) and width/height
    ``aspect``: from the south at ``elevation_deg`` above the horizon, or from straight above
    (nudged south so orbit controls keep +z up)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    lo, hi = p.min(0), p.max(0)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, min_radius)
    half = min(fov, 2 * math.atan(math.tan(fov / 2) * max(aspect, 1e-3))) / 2  # narrower of the two
    dist = 1.1 * radius / math.sin(max(half, 1e-3))
    if top_down:  # the box's footprint fills the frame (a sphere around it would leave a wide margin)
        t = math.tan(fov / 2)
        span = np.maximum(hi - lo, 2 * min_radius)
        dist = 1.08 * max(span[1] / 2 / t, span[0] / 2 / (t * max(aspect, 1e-3))) + span[2] / 2
        direction = np.array([0.0, -1e-3, 1.0])
    else:
        e = math.radians(elevation_deg)
        direction = np.array([0.0, -math.cos(e), math.sin(e)])
    direction /= np.linalg.norm(direction)
    return centre + dist * direction, centre

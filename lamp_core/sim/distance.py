"""Free-space distances over a site's ground truth (SPL's ``l*``): the exact visibility graph
over the building corners (:func:`free_space_distance`) and a grid Dijkstra to cross-check it."""

from __future__ import annotations

import math

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from ..config import require
from ..errors import LampError
from ..geometry import points_in_boxes, segments_hit_boxes


def _truth_boxes(truth: dict) -> np.ndarray:
    obs = truth.get("obstacles")
    if not isinstance(obs, list):
        raise LampError("truth has no 'obstacles' list", code="BAD_TRUTH", pointer="/obstacles")
    try:
        boxes = np.array([[*o["min"][:2], *o["max"][:2]] for o in obs], dtype=np.float64).reshape(-1, 4)
    except (KeyError, TypeError, ValueError) as e:
        raise LampError(f"truth obstacles must be {{'min': [x, y], 'max': [x, y]}}: {e}", code="BAD_TRUTH",
                        pointer="/obstacles") from None
    if not np.isfinite(boxes).all() or np.any(boxes[:, 2:] <= boxes[:, :2]):
        raise LampError("truth obstacle with non-finite or empty extent", code="BAD_TRUTH", pointer="/obstacles")
    return boxes


def _xy(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if len(a) < 2 or not np.isfinite(a[:2]).all():
        raise LampError(f"{name} must be finite [x, y, ...], got {v!r}", code="BAD_POSE", pointer=name)
    return a[:2]


def segment_hits_obstacle(truth: dict, p, q) -> bool:
    """Whether the straight segment ``p → q`` (x, y; extra coordinates ignored) passes through
    the interior of any obstacle of ``truth`` (touching an edge or corner does not count)."""
    return bool(segments_hit_boxes(_xy(p, "p")[None], _xy(q, "q")[None], _truth_boxes(truth))[0])


_CORNER_CACHE: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
_CORNER_EPS = 1e-6


def _corner_graph(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Box corners pushed ``_CORNER_EPS`` outwards (those free of every box) ``[K, 2]`` and their
    pairwise visibility distances ``[K, K]`` (``inf`` where the segment crosses a box)."""
    key = boxes.tobytes()
    hit = _CORNER_CACHE.get(key)
    if hit is not None:
        return hit
    e = _CORNER_EPS
    x0, y0, x1, y1 = boxes[:, 0] - e, boxes[:, 1] - e, boxes[:, 2] + e, boxes[:, 3] + e
    c = np.concatenate([np.stack([x0, y0], 1), np.stack([x1, y0], 1), np.stack([x1, y1], 1),
                        np.stack([x0, y1], 1)])  # [4B, 2]
    c = c[~points_in_boxes(c, boxes)]
    K = len(c)
    ii, jj = np.triu_indices(K, 1)
    D = np.full((K, K), np.inf)
    if K:
        blocked = segments_hit_boxes(c[ii], c[jj], boxes)
        d = np.linalg.norm(c[ii] - c[jj], axis=1)
        d[blocked] = np.inf
        D[ii, jj] = d
        D[jj, ii] = d
    if len(_CORNER_CACHE) > 16:
        _CORNER_CACHE.clear()
    _CORNER_CACHE[key] = (c, D)
    return c, D


def free_space_distance(truth: dict, start_xy, target_xy, radius: float, cell: float | None = None) -> float:
    """Length (m) of the shortest obstacle-free path from ``start_xy`` to the disc of ``radius``
    around ``target_xy`` (``inf`` when there is none; 0 when the start is in the disc).

    ``cell=None``: exact shortest path among the axis-aligned obstacles — Dijkstra on the
    visibility graph of start and box corners, then a last straight leg to the disc (towards
    its centre, or to one of 64 points on its rim when the centre is hidden, which
    overestimates by at most ``radius·(1 - cos(π/64))``). ``cell=<m>``: 8-connected grid
    Dijkstra on cells of that size inside ``truth["bounds"]`` (approximate; a cross-check).
    """
    require(isinstance(radius, (int, float)) and math.isfinite(radius) and radius >= 0, "free_space_distance",
            "radius", radius, "must be a finite number >= 0")
    boxes = _truth_boxes(truth)
    s, t = _xy(start_xy, "start_xy"), _xy(target_xy, "target_xy")
    if points_in_boxes(s[None], boxes)[0]:
        raise LampError(f"start {s.tolist()} is inside an obstacle", code="BAD_POSE", pointer="start_xy")
    if cell is not None:
        return _grid_distance(truth, boxes, s, t, float(radius), float(cell))
    if np.linalg.norm(s - t) <= radius:
        return 0.0
    corners, Dcc = _corner_graph(boxes)
    K = len(corners)
    nodes = np.concatenate([s[None], corners])  # [V, 2], node 0 = start
    V = K + 1
    G = np.full((V, V), np.inf)
    G[1:, 1:] = Dcc
    if K:
        d0 = np.linalg.norm(corners - s, axis=1)
        d0[segments_hit_boxes(np.repeat(s[None], K, 0), corners, boxes)] = np.inf
        G[0, 1:] = d0
        G[1:, 0] = d0
    fin = np.isfinite(G)
    rows, cols = np.nonzero(fin)
    graph = csr_matrix((np.maximum(G[rows, cols], 1e-12), (rows, cols)), shape=(V, V))
    dist = dijkstra(graph, directed=False, indices=0)  # [V]
    reach = np.isfinite(dist)
    ang = 2 * np.pi * np.arange(64) / 64
    rim = t[None] + radius * np.stack([np.cos(ang), np.sin(ang)], 1)  # [64, 2]
    rim = rim[~points_in_boxes(rim, boxes)] if radius > 0 else np.zeros((0, 2))
    targets = np.concatenate([t[None], rim])  # [T, 2]
    vi = np.nonzero(reach)[0]
    P = np.repeat(nodes[vi], len(targets), 0)
    Q = np.tile(targets, (len(vi), 1))
    vis = ~segments_hit_boxes(P, Q, boxes).reshape(len(vi), len(targets))
    leg = np.linalg.norm(nodes[vi, None, :] - targets[None], axis=2)  # [R, T]
    leg[:, 0] = np.maximum(leg[:, 0] - radius, 0.0)
    total = np.where(vis, dist[vi, None] + leg, np.inf)
    return float(total.min()) if total.size else math.inf


def _grid_distance(truth: dict, boxes: np.ndarray, s: np.ndarray, t: np.ndarray, radius: float,
                   cell: float) -> float:
    require(math.isfinite(cell) and cell > 0, "free_space_distance", "cell", cell, "must be a finite number > 0")
    b = truth.get("bounds") or {}
    try:
        lo, hi = np.asarray(b["min"][:2], float), np.asarray(b["max"][:2], float)
    except (KeyError, TypeError):
        raise LampError("truth has no 'bounds' {'min', 'max'} (needed by the grid distance)", code="BAD_TRUTH",
                        pointer="/bounds") from None
    lo = np.minimum(lo, np.minimum(s, t) - cell)
    hi = np.maximum(hi, np.maximum(s, t) + cell)
    W, H = int(np.ceil((hi[0] - lo[0]) / cell)), int(np.ceil((hi[1] - lo[1]) / cell))
    if W * H > 4_000_000:
        raise LampError(f"grid of {W}x{H} cells is too large; use a larger cell", code="BAD_QUERY")
    xs, ys = lo[0] + cell * (np.arange(W) + 0.5), lo[1] + cell * (np.arange(H) + 0.5)
    X, Y = np.meshgrid(xs, ys)  # [H, W]
    free = ~points_in_boxes(np.stack([X.ravel(), Y.ravel()], 1), boxes).reshape(H, W)
    idx = np.full((H, W), -1, dtype=np.int64)
    idx[free] = np.arange(int(free.sum()))
    rows, cols, wts = [], [], []
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        y0, y1 = 0, H - dy
        x0, x1 = max(0, -dx), W - max(0, dx)
        a = free[y0:y1, x0:x1] & free[y0 + dy:y1 + dy, x0 + dx:x1 + dx]
        if dx and dy:  # no corner cutting
            a &= free[y0 + dy:y1 + dy, x0:x1] & free[y0:y1, x0 + dx:x1 + dx]
        rows.append(idx[y0:y1, x0:x1][a])
        cols.append(idx[y0 + dy:y1 + dy, x0 + dx:x1 + dx][a])
        wts.append(np.full(int(a.sum()), cell * math.hypot(dx, dy)))
    n = int(free.sum())
    graph = csr_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    si = (int((s[1] - lo[1]) // cell), int((s[0] - lo[0]) // cell))
    if idx[si] < 0:
        raise LampError(f"start {s.tolist()} falls in a blocked grid cell", code="BAD_POSE", pointer="start_xy")
    dist = dijkstra(graph, directed=False, indices=int(idx[si]))
    near = free & (np.hypot(X - t[0], Y - t[1]) <= max(radius, 0.75 * cell))
    if not near.any():
        return math.inf
    return float(dist[idx[near]].min())

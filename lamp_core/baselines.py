"""Explicit language maps the implicit map is compared against (the paper's baselines).

* **Node maps** (LM-Nav / HOV-SG style, :class:`NodeMap`): an embedding stored at each of a
  set of poses; a query picks the pose whose stored embedding is most similar to the goal and
  goes on ``approach_m`` along its optical axis, as the implicit map's fine stage does.
  Variants: *dense* (every capture pose), *sparse, memory-matched* (the node count whose
  bytes equal the implicit bundle's, :func:`match_node_count`) and *sparse, count-matched*
  (the implicit map's own sampled nodes, :class:`ExplicitNodeMap`).
* **Grid maps** (VLMaps / CoW style, :class:`GridMap`): a 2-D grid over the level whose
  cells hold the mean embedding of the observations that saw them. Each camera's embedding
  is splatted over the cells inside its view frustum (:func:`frustum_pairs`: cell centre
  within ``range_m`` in the floor plane and within the horizontal field of view), with
  occlusion where the world's buildings are known (the segment from the camera to the cell
  centre must not cross one). A query picks the best cell; the path is the route to the
  graph node nearest that cell, then at most ``approach_m`` straight towards it.
  Cell size: dense (about 0.5 m) or memory-matched (:func:`match_grid_cells`).

Every map answers with a :class:`BaselineResult` and routes on a :class:`Router` (scipy's
C Dijkstra on a :class:`lamp_core.graph.TopoGraph`, like the planner). Memory is counted
honestly: ``bytes_at_rest`` is what the map needs to answer (stored vectors, poses, cell
indices and the routing graph's file), ``resident_nbytes`` the query-time caches.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
from scipy.sparse import csr_matrix, issparse
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from .config import require, require_nonneg, require_positive
from .errors import QueryError
from .geometry import step_along_view
from .planner import Planner, PlannerConfig


@dataclass
class BaselineResult:
    goal_pose: np.ndarray  # [7] (grid maps: the approach point, the route's last node's orientation)
    goal_node: int  # routing-graph node the route ends at
    goal_score: float  # cosine of the chosen stored vector to the goal
    coarse_nodes: list[int]
    length_m: float
    timing_ms: float
    path: np.ndarray | None = None  # [P, 3] start -> route -> goal


# --------------------------------------------------------------------------- memory
def file_nbytes(write: Callable[[Path], Any], name: str = "part.npz") -> int:
    """Bytes at rest of what ``write(path)`` writes (written to a temporary directory)."""
    with tempfile.TemporaryDirectory(prefix="lamp-bytes-") as d:
        p = Path(d) / name
        write(p)
        return int(p.stat().st_size)


def graph_file_nbytes(graph) -> int:
    """Bytes at rest of ``graph`` as the bundle stores it (``graph.npz``)."""
    return file_nbytes(graph.save, "graph.npz")


SKIP_ATTRS = ("graph", "field", "map", "meta")
"""Attributes :func:`resident_nbytes` does not follow: what is loaded from rest, not cached."""


def resident_nbytes(obj: Any, _seen: set[int] | None = None) -> int:
    """Bytes held by the numpy arrays, scipy sparse matrices and KD-trees among ``obj``'s
    attributes (and inside lists, tuples and dicts of them), not following
    :data:`SKIP_ATTRS`: the query-time caches an object adds to what was loaded."""
    seen = set() if _seen is None else _seen
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    if isinstance(obj, np.ndarray):
        return int(obj.nbytes)
    if issparse(obj):
        return sum(int(getattr(obj, a).nbytes) for a in ("data", "indices", "indptr", "row", "col")
                   if hasattr(obj, a))
    if isinstance(obj, cKDTree):
        return int(obj.data.nbytes + obj.indices.nbytes)
    if isinstance(obj, dict):
        return sum(resident_nbytes(v, seen) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(resident_nbytes(v, seen) for v in obj)
    if hasattr(obj, "__dict__") and not isinstance(obj, type):
        import torch

        if isinstance(obj, torch.nn.Module):  # the field's weights are counted at rest
            return 0
        return sum(resident_nbytes(v, seen) for k, v in vars(obj).items() if k not in SKIP_ATTRS)
    return 0


# --------------------------------------------------------------------------- routing
class Router:
    """Shortest traversed routes on a graph; Dijkstra trees cached per start node."""

    def __init__(self, graph, cache_size: int = 256):
        self.graph = graph
        self.node_pos = np.asarray(graph.poses[:, :3], dtype=np.float64)  # [K, 3]
        self._tree = cKDTree(self.node_pos)
        self._adj = graph.adjacency(weighted=True, eps=1e-9)
        self._edge = graph.edge_lookup()
        self._trees: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._cache_size = cache_size

    def nearest(self, xyz: np.ndarray) -> np.ndarray:
        """Nearest node of each position ``[M, 3]`` -> ``[M]``."""
        return self._tree.query(np.asarray(xyz, dtype=np.float64).reshape(-1, 3))[1].astype(np.int64)

    def path(self, start_xyz: np.ndarray, goal: int, goal_xyz: np.ndarray | None = None
             ) -> tuple[list[int], np.ndarray, float]:
        """Route from the node nearest ``start_xyz`` to node ``goal`` (then to ``goal_xyz``):
        ``(nodes, points [P, 3] from the start position, length m)``."""
        s = np.asarray(start_xyz, dtype=np.float64)[:3]
        start = int(self.nearest(s)[0])
        tree = self._trees.get(start)
        if tree is None:
            if len(self._trees) >= self._cache_size:
                self._trees.clear()
            tree = self._trees[start] = dijkstra(self._adj, directed=False, indices=start,
                                                 return_predecessors=True)
        dist, pred = tree
        if not np.isfinite(dist[goal]):
            raise QueryError(f"no traversable route from node {start} to node {goal}", code="NO_VALID_ROUTE")
        nodes = [int(goal)]
        while nodes[-1] != start:
            nodes.append(int(pred[nodes[-1]]))
        nodes.reverse()
        n = self.graph.num_nodes
        pts = [s[None], self.node_pos[nodes[:1]]]
        pts += [self.graph.polyline(self._edge[min(a, b) * n + max(a, b)], a)[1:] for a, b in zip(nodes, nodes[1:])]
        if goal_xyz is not None:
            pts.append(np.asarray(goal_xyz, dtype=np.float64).reshape(1, 3))
        p = np.concatenate(pts, 0)
        return nodes, p, float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


# --------------------------------------------------------------------------- node maps
class NodeMap:
    """Embeddings stored at poses; the goal is the pose of the most similar one.

    ``poses [M, 7]``, ``emb [M, d]`` (normalised here). Routing is on ``router``'s graph:
    when ``rows_are_nodes`` the rows are that graph's nodes (no poses stored beyond the
    graph's); otherwise the route ends at the node nearest the chosen pose and goes on
    straight to it, and the poses are stored (float32) with the vectors.
    """

    def __init__(self, poses: np.ndarray, emb: np.ndarray, router: Router, *, rows_are_nodes: bool = False,
                 graph_bytes: int | None = None, approach_m: float | None = None):
        emb = np.asarray(emb, dtype=np.float32)
        if emb.ndim != 2 or len(emb) != len(poses) or len(emb) == 0:
            raise QueryError(f"node map needs [M, d] embeddings for its {len(poses)} poses, got {emb.shape}",
                             code="NO_BASELINE")
        self.emb = emb / np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)  # [M, d]
        self.poses = np.asarray(poses, dtype=np.float64)  # [M, 7]
        self.dim = int(emb.shape[1])
        self.router = router
        self.rows_are_nodes = rows_are_nodes
        if rows_are_nodes and len(poses) != router.graph.num_nodes:
            raise QueryError(f"{len(poses)} rows but the graph has {router.graph.num_nodes} nodes", code="NO_BASELINE")
        self.row_node = np.arange(len(poses)) if rows_are_nodes else router.nearest(self.poses[:, :3])  # [M]
        self._graph_bytes = graph_bytes
        self.approach_m = PlannerConfig.approach_m if approach_m is None else float(approach_m)
        require(self.approach_m >= 0, "NodeMap", "approach_m", approach_m, "must be >= 0")

    def nbytes(self) -> int:
        """Bytes of the stored vectors (float32)."""
        return int(self.emb.nbytes)

    def bytes_at_rest(self) -> int:
        """Vectors + poses not already in the graph (7 float32 each) + the routing graph's file."""
        if self._graph_bytes is None:
            self._graph_bytes = graph_file_nbytes(self.router.graph)
        extra = 0 if self.rows_are_nodes else len(self.poses) * 7 * 4
        return self.nbytes() + extra + self._graph_bytes

    def resident_nbytes(self) -> int:
        return resident_nbytes(self.router) + int(self.row_node.nbytes)

    def check_goal(self, goal: np.ndarray) -> np.ndarray:
        return Planner.check_goal(self, goal)  # the one goal check (uses self.dim only)

    def query(self, goal: np.ndarray, start_pose: np.ndarray) -> BaselineResult:
        t0 = time.perf_counter()
        z = self.check_goal(goal)
        sims = self.emb @ z  # [M]
        best = int(np.argmax(sims))
        node = int(self.row_node[best])
        # The same approach step as the implicit map's fine stage: on along the best pose's optical axis.
        goal = step_along_view(self.poses[best], self.approach_m)
        nodes, pts, length = self.router.path(start_pose, node, goal[:3] if self.approach_m > 0 or
                                              not self.rows_are_nodes else None)
        return BaselineResult(goal, node, float(sims[best]), nodes, length, (time.perf_counter() - t0) * 1e3, pts)


class ExplicitNodeMap(NodeMap):
    """The count-matched node map: embeddings at the sampled nodes of a
    :class:`lamp_core.lampmap.LampMap` (the bundle's ``explicit.npy``, or ``node_embeddings``,
    e.g. ``capture.embeddings[graph.source_index]``), routed on the same graph."""

    def __init__(self, lamp_map, node_embeddings: np.ndarray | None = None):
        emb = lamp_map.explicit if node_embeddings is None else node_embeddings
        if emb is None:
            raise QueryError("bundle has no explicit node embeddings (explicit.npy)", code="NO_BASELINE")
        super().__init__(lamp_map.graph.poses, emb, Router(lamp_map.graph), rows_are_nodes=True)
        self.map = lamp_map


# --------------------------------------------------------------------------- grid maps
@dataclass(frozen=True)
class GridConfig:
    """A VLMaps / CoW-style grid of mean embeddings."""

    cell_m: float = 0.5
    """Cell side (m)."""
    range_m: float = 20.0
    """A camera's embedding is credited to the cells whose centres lie within this distance
    (m, floor plane) inside its field of view. An image-level embedding does not say how far
    away what it shows is; the simulator's objects weigh little beyond ~20 m."""
    hfov_deg: float = 90.0
    """Horizontal field of view of the cameras (deg)."""
    occlusion: bool = True
    """Skip cells hidden behind a known building (needs the world's footprints)."""
    approach_m: float = 2.0
    """After the route to the node nearest the best cell, go on at most this far (m) towards
    the cell (the implicit map's fine stage keeps its goal within 2 m of a visited position)."""

    def __post_init__(self) -> None:
        require_positive(self, "cell_m", "range_m", "hfov_deg")
        require_nonneg(self, "approach_m")
        require(self.hfov_deg < 360, "GridConfig", "hfov_deg", self.hfov_deg, "must be < 360")


def frustum_pairs(positions: np.ndarray, yaws: np.ndarray, origin: np.ndarray, shape: tuple[int, int],
                  cfg: GridConfig, boxes: np.ndarray | None = None):
    """Yield ``(camera [P], cell [P])`` index arrays, chunk by chunk, of every cell inside a
    camera's splat frustum: the cell centre ``v`` (relative to the camera, floor plane) has
    ``|v| <= cfg.range_m`` and ``v · u >= |v| cos(hfov/2)`` (``u`` the unit heading of ``yaws
    [N]``: the bearing is within half the field of view), and (with ``boxes [B, 4]`` and
    ``cfg.occlusion``) the segment camera -> centre crosses no box interior
    (:func:`lamp_core.sim.segments_hit_boxes`). Cells are ``iy * nx + ix`` of a grid of
    ``shape = (ny, nx)`` cells of side ``cfg.cell_m`` whose corner is ``origin [2]``."""
    from .sim import segments_hit_boxes

    ny, nx = shape
    c = cfg.cell_m
    pos = np.asarray(positions, dtype=np.float64)[:, :2]  # [N, 2]
    yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
    w = int(math.ceil(cfg.range_m / c)) + 1
    oy, ox = np.mgrid[-w:w + 1, -w:w + 1]
    keep = np.hypot(ox, oy) * c <= cfg.range_m + 1.5 * c  # window offsets that can be in range
    ox, oy = ox[keep], oy[keep]  # [W]
    cos_half = math.cos(math.radians(cfg.hfov_deg) / 2)
    boxes = None if boxes is None or not cfg.occlusion else np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    step = max(1, 2_000_000 // len(ox))  # cameras per chunk: about 2M candidate cells
    for a in range(0, len(pos), step):
        p, yw = pos[a:a + step], yaws[a:a + step]
        base = np.floor((p - origin) / c).astype(np.int64)  # [C, 2] cell of the camera
        ix = base[:, :1] + ox[None]  # [C, W]
        iy = base[:, 1:] + oy[None]
        ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        cx = origin[0] + (ix + 0.5) * c - p[:, :1]
        cy = origin[1] + (iy + 0.5) * c - p[:, 1:]
        dist = np.sqrt(cx * cx + cy * cy)
        ok &= dist <= cfg.range_m
        ok &= cx * np.cos(yw)[:, None] + cy * np.sin(yw)[:, None] >= dist * cos_half
        cam, k = np.nonzero(ok)
        cell = iy[cam, k] * nx + ix[cam, k]
        if boxes is not None and len(boxes) and len(cam):
            lo, hi = p.min(0) - cfg.range_m, p.max(0) + cfg.range_m
            near = boxes[(boxes[:, 2] > lo[0]) & (boxes[:, 0] < hi[0]) & (boxes[:, 3] > lo[1]) & (boxes[:, 1] < hi[1])]
            if len(near):
                P = p[cam]  # [P, 2]
                Q = origin + (np.stack([cell % nx, cell // nx], 1) + 0.5) * c  # [P, 2] cell centres
                smin, smax = np.minimum(P, Q), np.maximum(P, Q)
                hidden = np.zeros(len(cam), dtype=bool)
                for b in near:  # exact test only where the segment's bounding box meets the building
                    j = np.flatnonzero(~hidden & (smin[:, 0] <= b[2]) & (smax[:, 0] >= b[0])
                                       & (smin[:, 1] <= b[3]) & (smax[:, 1] >= b[1]))
                    if len(j):
                        hidden[j[segments_hit_boxes(P[j], Q[j], b[None])]] = True
                cam, cell = cam[~hidden], cell[~hidden]
        yield cam + a, cell


def grid_shape(lo: np.ndarray, hi: np.ndarray, cell_m: float) -> tuple[np.ndarray, tuple[int, int]]:
    """Corner and ``(ny, nx)`` of the grid of ``cell_m`` cells covering ``[lo, hi]`` (x, y)."""
    lo = np.asarray(lo, dtype=np.float64)[:2]
    span = np.maximum(np.asarray(hi, dtype=np.float64)[:2] - lo, cell_m)
    nx, ny = (int(v) for v in np.ceil(span / cell_m))
    return lo, (ny, nx)


def observation_counts(positions, yaws, lo, hi, cfg: GridConfig, boxes=None) -> np.ndarray:
    """Cameras that see each cell, ``[ny * nx]`` (int64)."""
    origin, shape = grid_shape(lo, hi, cfg.cell_m)
    counts = np.zeros(shape[0] * shape[1], dtype=np.int64)
    for _, cell in frustum_pairs(positions, yaws, origin, shape, cfg, boxes):
        counts += np.bincount(cell, minlength=len(counts))
    return counts


MAX_GRID_BUILD_BYTES = 8_000_000_000
"""Largest float32 accumulator :meth:`GridMap.build` allocates (cells x dimension x 4 bytes)."""


class GridMap:
    """Mean embeddings of the observed cells of a 2-D grid; queries pick the best cell."""

    INDEX_BYTES = 4
    """Stored per observed cell beside its vector: its int32 index in the grid."""

    def __init__(self, origin: np.ndarray, shape: tuple[int, int], cells: np.ndarray, emb: np.ndarray,
                 counts: np.ndarray, router: Router, cfg: GridConfig, height: float, graph_bytes: int | None = None):
        self.origin, self.shape, self.cfg = np.asarray(origin, dtype=np.float64), shape, cfg
        self.cells = np.asarray(cells, dtype=np.int64)  # [C] observed cells, ascending
        self.emb = np.asarray(emb, dtype=np.float32)  # [C, d] unit
        self.counts = np.asarray(counts, dtype=np.int64)  # [C] observations per cell
        self.dim = int(self.emb.shape[1])
        self.router = router
        self.height = float(height)
        nx = shape[1]
        self.centres = self.origin + (np.stack([self.cells % nx, self.cells // nx], 1) + 0.5) * cfg.cell_m  # [C, 2]
        self._graph_bytes = graph_bytes

    @classmethod
    def build(cls, positions: np.ndarray, yaws: np.ndarray, emb: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              router: Router, cfg: GridConfig | None = None, boxes: np.ndarray | None = None,
              max_cells: int | None = None, progress: bool = False) -> "GridMap":
        """Splat ``emb [N, d]`` of cameras at ``positions [N, 3]`` looking along ``yaws [N]``
        over a grid covering ``[lo, hi]``. ``max_cells`` keeps only that many observed cells
        (the most observed; ties to the lower index): memory matching."""
        cfg = cfg or GridConfig()
        origin, shape = grid_shape(lo, hi, cfg.cell_m)
        n_cells = shape[0] * shape[1]
        emb = np.asarray(emb, dtype=np.float32)
        need = n_cells * emb.shape[1] * 4
        if need > MAX_GRID_BUILD_BYTES:
            raise QueryError(f"a {shape[1]} x {shape[0]} grid of {cfg.cell_m:g} m cells needs {need / 1e9:.1f} GB "
                             f"to build (limit {MAX_GRID_BUILD_BYTES / 1e9:.0f} GB): use a coarser cell_m",
                             code="NO_BASELINE")
        sums = np.zeros((n_cells, emb.shape[1]), dtype=np.float32)
        counts = np.zeros(n_cells, dtype=np.int64)
        chunks = frustum_pairs(positions, yaws, origin, shape, cfg, boxes)
        if progress:
            from tqdm.auto import tqdm

            chunks = tqdm(chunks, desc=f"grid splat {cfg.cell_m:g} m", leave=False, mininterval=1.0)
        for cam, cell in chunks:
            if not len(cam):
                continue
            uc, local = np.unique(cell, return_inverse=True)
            c0 = int(cam.min())
            A = csr_matrix((np.ones(len(cam), np.float32), (local, cam - c0)), shape=(len(uc), int(cam.max()) - c0 + 1))
            sums[uc] += A @ emb[c0:int(cam.max()) + 1]
            counts[uc] += np.bincount(local, minlength=len(uc))
        seen = np.flatnonzero(counts > 0)
        if max_cells is not None and len(seen) > max_cells:
            order = np.lexsort((seen, -counts[seen]))[:max_cells]
            seen = np.sort(seen[order])
        if len(seen) == 0:
            raise QueryError("no grid cell is inside any camera's view", code="NO_BASELINE")
        e = sums[seen]
        e /= np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-12)
        return cls(origin, shape, seen, e, counts[seen], router, cfg, float(np.median(np.asarray(positions)[:, 2])))

    @property
    def n_cells(self) -> int:
        return int(len(self.cells))

    def cell_bytes(self) -> int:
        return self.dim * 4 + self.INDEX_BYTES

    def bytes_at_rest(self) -> int:
        """Observed cells (float32 vector + int32 index each), the grid's corner, cell size and
        shape (4 × 8 bytes), and the routing graph's file."""
        if self._graph_bytes is None:
            self._graph_bytes = graph_file_nbytes(self.router.graph)
        return self.n_cells * self.cell_bytes() + 32 + self._graph_bytes

    def resident_nbytes(self) -> int:
        return resident_nbytes(self.router) + int(self.centres.nbytes + self.counts.nbytes)

    def check_goal(self, goal: np.ndarray) -> np.ndarray:
        return Planner.check_goal(self, goal)

    def query(self, goal: np.ndarray, start_pose: np.ndarray) -> BaselineResult:
        t0 = time.perf_counter()
        z = self.check_goal(goal)
        sims = self.emb @ z  # [C]
        best = int(np.argmax(sims))
        target = np.array([*self.centres[best], self.height])
        node = int(self.router.nearest(target)[0])
        npos = self.router.node_pos[node]
        gap = target - npos
        gap[2] = 0.0
        d = float(np.linalg.norm(gap))
        goal_xyz = npos + gap * (min(d, self.cfg.approach_m) / d) if d > 1e-9 else npos.copy()
        nodes, pts, length = self.router.path(start_pose, node, goal_xyz)
        pose = np.concatenate([goal_xyz, self.router.graph.poses[node, 3:]])
        return BaselineResult(pose, node, float(sims[best]), nodes, length, (time.perf_counter() - t0) * 1e3, pts)


# --------------------------------------------------------------------------- memory matching
def match_grid_cells(positions, yaws, lo, hi, cfg: GridConfig, target_bytes: int, fixed_bytes: int,
                     dim: int, boxes=None, iters: int = 14) -> tuple[GridConfig, int]:
    """Cell size and cell count of the grid whose bytes at rest equal ``target_bytes``
    (``fixed_bytes``: the routing graph and header) within one cell: the coarsest cell size
    (log bisection between ``cfg.cell_m`` and the site's extent) whose grid still observes at
    least that many cells; :meth:`GridMap.build` keeps the most observed of them."""
    per = dim * 4 + GridMap.INDEX_BYTES
    want = int((target_bytes - fixed_bytes - 32) // per)
    if want < 1:
        raise QueryError(f"a memory budget of {target_bytes} bytes leaves no room for a grid cell "
                         f"(routing graph {fixed_bytes} bytes)", code="NO_BASELINE")
    a, b = math.log(cfg.cell_m), math.log(max(float(np.max(np.asarray(hi)[:2] - np.asarray(lo)[:2])), cfg.cell_m * 2))

    def observed(cell: float) -> int:
        return int((observation_counts(positions, yaws, lo, hi, GridConfig(**{**cfg.__dict__, "cell_m": cell}),
                                       boxes) > 0).sum())

    # (When no probe reaches ``want``, ``a`` stays at ``cfg.cell_m`` and the whole grid is kept.)
    for _ in range(iters):
        m = (a + b) / 2
        if observed(math.exp(m)) >= want:
            a = m
        else:
            b = m
    return GridConfig(**{**cfg.__dict__, "cell_m": float(math.exp(a))}), want


def match_node_count(bytes_of: Callable[[int], int], target_bytes: int, n_max: int) -> tuple[int, int]:
    """The node count ``K`` in ``[1, n_max]`` with ``bytes_of(K) <= target_bytes < bytes_of(K + 1)``
    (bisection; ``bytes_of`` need only be roughly increasing, the bracket holds whatever it
    does), or the ends when the target is outside. Returns ``(K, bytes_of(K))``. A linear fit
    through two probes narrows the first bracket, so few samplings are needed."""
    memo: dict[int, int] = {}

    def f(k: int) -> int:
        if k not in memo:
            memo[k] = int(bytes_of(k))
        return memo[k]

    lo, hi = 1, n_max
    if f(hi) <= target_bytes:
        return hi, f(hi)
    if f(lo) > target_bytes:
        return lo, f(lo)
    p = max(1, n_max // 4)
    slope = (f(p) - f(1)) / max(1, p - 1)
    guess = int(round(1 + (target_bytes - f(1)) / slope)) if slope > 0 else p
    for g in (p, guess - max(2, guess // 50), guess + max(2, guess // 50)):
        if lo < g < hi:  # keeps f(lo) <= target < f(hi)
            if f(g) <= target_bytes:
                lo = g
            else:
                hi = g
    while hi - lo > 1:
        m = (lo + hi) // 2
        if f(m) <= target_bytes:
            lo = m
        else:
            hi = m
    return lo, f(lo)

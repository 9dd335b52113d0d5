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
  The image-level splat cannot say where in the frustum an object was; the grid that
  localises (:meth:`GridMap.build_observed`) splats a capture's per-object observations
  (each visible object's embedding at its bearing and range, :mod:`lamp_core.observations`)
  at their cells instead, the background over the frustum, as VLMaps projects pixels with depth.

Every map answers with a :class:`BaselineResult` and routes on a :class:`Router` (scipy's
C Dijkstra on a :class:`lamp_core.graph.TopoGraph`, like the planner). Memory is counted
honestly: ``bytes_at_rest`` is what the map needs to answer (stored vectors, poses, cell
indices and the routing graph's file), ``resident_nbytes`` the query-time caches and
``ram_nbytes`` everything a loaded map holds in RAM to answer (:func:`ram_nbytes`).

Precision: the stored vectors are kept at a storage precision (:data:`PRECISIONS`, default
:data:`DEFAULT_PRECISION` = fp16, as the implicit map stores its field, keyframes and atoms)
and charged at it; the map answers with those rounded values (held in RAM as a float32
working copy, as the planner holds its float32 caches of the field's outputs). ``"fp32"``
reproduces the earlier accounting.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
from scipy.sparse import issparse
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from .config import require
from .errors import QueryError
from .geometry import step_along_view
from .gridmap import (MAX_GRID_BUILD_BYTES, GridConfig, SplatGrid, frustum_pairs, grid_shape,  # noqa: F401
                      observation_counts)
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


PRECISIONS: dict[str, type] = {"fp16": np.float16, "fp32": np.float32}
"""Storage precisions of the baselines' vectors."""
DEFAULT_PRECISION = "fp16"
"""The baselines' default storage precision: the implicit map's (its field, keyframes and atoms are fp16)."""


def precision_dtype(precision: str) -> type:
    """The numpy dtype of a storage precision name (:data:`PRECISIONS`)."""
    require(precision in PRECISIONS, "baseline", "precision", precision, f"must be one of {sorted(PRECISIONS)}")
    return PRECISIONS[precision]


def at_precision(a: np.ndarray, precision: str) -> np.ndarray:
    """``a`` rounded to ``precision`` and held as float32 (the values the map stores, in a
    working dtype the BLAS multiplies fast)."""
    return np.asarray(a, dtype=np.float32).astype(precision_dtype(precision)).astype(np.float32)


SKIP_ATTRS = ("graph", "field", "map", "meta")
"""Attributes :func:`resident_nbytes` does not follow: what is loaded from rest, not cached."""
RAM_SKIP_ATTRS = ("map", "meta")
"""Attributes :func:`ram_nbytes` does not follow (a count-matched node map's bundle, metadata)."""


def resident_nbytes(obj: Any, _seen: set[int] | None = None, *, skip: tuple[str, ...] = SKIP_ATTRS,
                    modules: bool = False) -> int:
    """Bytes held by the numpy arrays, scipy sparse matrices and KD-trees among ``obj``'s
    attributes (and inside lists, tuples and dicts of them), not following ``skip``
    (default :data:`SKIP_ATTRS`: the query-time caches an object adds to what was loaded).
    ``modules``: count torch modules' parameters and buffers and torch tensors too
    (:func:`ram_nbytes`); otherwise they are skipped."""
    seen = set() if _seen is None else _seen
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    if isinstance(obj, np.ndarray):  # a view counts its base array's buffer, once
        root = obj
        while isinstance(root.base, np.ndarray):
            root = root.base
        if root is obj:
            return int(obj.nbytes)
        if id(root) in seen:
            return 0
        seen.add(id(root))
        return int(root.nbytes)
    if issparse(obj):
        return sum(int(getattr(obj, a).nbytes) for a in ("data", "indices", "indptr", "row", "col")
                   if hasattr(obj, a))
    if isinstance(obj, cKDTree):  # its points are the array it was built on when that was float64 and contiguous
        return resident_nbytes(obj.data, seen, skip=skip, modules=modules) + int(obj.indices.nbytes)
    if isinstance(obj, dict):
        return sum(resident_nbytes(v, seen, skip=skip, modules=modules) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(resident_nbytes(v, seen, skip=skip, modules=modules) for v in obj)
    import torch

    if isinstance(obj, torch.Tensor):
        return int(obj.numel() * obj.element_size()) if modules else 0
    if isinstance(obj, torch.nn.Module):  # the field's weights: at rest, and in RAM when ``modules``
        if not modules:
            return 0
        ts = [t for t in (*obj.parameters(), *obj.buffers()) if id(t) not in seen]
        seen.update(id(t) for t in ts)
        return sum(int(t.numel() * t.element_size()) for t in ts)
    if hasattr(obj, "__dict__") and not isinstance(obj, type):
        return sum(resident_nbytes(v, seen, skip=skip, modules=modules) for k, v in vars(obj).items()
                   if k not in skip)
    return 0


def ram_nbytes(obj: Any) -> int:
    """Bytes a loaded map holds in RAM to answer a query: every numpy array, sparse matrix,
    KD-tree, torch tensor and module weight reachable from ``obj`` (its graph, stored vectors,
    field weights and query-time caches alike), not following :data:`RAM_SKIP_ATTRS`; each
    object counted once. For the implicit map pass its planner."""
    return resident_nbytes(obj, skip=RAM_SKIP_ATTRS, modules=True)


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
    straight to it, and the poses are stored (float32) with the vectors. The vectors are
    stored at ``precision`` (:data:`PRECISIONS`): ``emb`` holds the rounded values.
    """

    def __init__(self, poses: np.ndarray, emb: np.ndarray, router: Router, *, rows_are_nodes: bool = False,
                 graph_bytes: int | None = None, approach_m: float | None = None,
                 precision: str = DEFAULT_PRECISION):
        emb = np.asarray(emb, dtype=np.float32)
        if emb.ndim != 2 or len(emb) != len(poses) or len(emb) == 0:
            raise QueryError(f"node map needs [M, d] embeddings for its {len(poses)} poses, got {emb.shape}",
                             code="NO_BASELINE")
        self.precision = precision
        self.emb = at_precision(emb / np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12),
                                precision)  # [M, d] unit, rounded to the storage precision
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

    def stored_vectors(self) -> np.ndarray:
        """The vectors as stored at rest (``[M, d]`` at the storage precision)."""
        return self.emb.astype(precision_dtype(self.precision))

    def nbytes(self) -> int:
        """Bytes of the stored vectors (at the storage precision)."""
        return int(self.emb.size * np.dtype(precision_dtype(self.precision)).itemsize)

    def bytes_at_rest(self) -> int:
        """Vectors + poses not already in the graph (7 float32 each) + the routing graph's file."""
        if self._graph_bytes is None:
            self._graph_bytes = graph_file_nbytes(self.router.graph)
        extra = 0 if self.rows_are_nodes else len(self.poses) * 7 * 4
        return self.nbytes() + extra + self._graph_bytes

    def resident_nbytes(self) -> int:
        return resident_nbytes(self.router) + int(self.row_node.nbytes)

    def ram_nbytes(self) -> int:
        """Everything held in RAM to answer (:func:`ram_nbytes`): vectors, poses, graph, caches."""
        return ram_nbytes(self)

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

    def __init__(self, lamp_map, node_embeddings: np.ndarray | None = None, precision: str = DEFAULT_PRECISION):
        emb = lamp_map.explicit if node_embeddings is None else node_embeddings
        if emb is None:
            raise QueryError("bundle has no explicit node embeddings (explicit.npy)", code="NO_BASELINE")
        super().__init__(lamp_map.graph.poses, emb, Router(lamp_map.graph), rows_are_nodes=True, precision=precision)
        self.map = lamp_map


# --------------------------------------------------------------------------- grid maps
class GridMap(SplatGrid):
    """Mean embeddings of the observed cells of a 2-D grid; queries pick the best cell. The
    cells' vectors are stored at ``precision`` (:data:`PRECISIONS`): ``emb`` holds the rounded values."""

    INDEX_BYTES = 4
    """Stored per observed cell beside its vector: its int32 index in the grid."""

    def __init__(self, origin: np.ndarray, shape: tuple[int, int], cells: np.ndarray, emb: np.ndarray,
                 counts: np.ndarray, cfg: GridConfig, height: float, *, router: Router,
                 graph_bytes: int | None = None, precision: str = DEFAULT_PRECISION):
        super().__init__(origin, shape, cells, emb, counts, cfg, height)
        self.precision = precision
        self.emb = at_precision(self.emb, precision)  # [C, d]
        self.router = router
        self._graph_bytes = graph_bytes

    @classmethod
    def build(cls, positions: np.ndarray, yaws: np.ndarray, emb: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              router: Router, cfg: GridConfig | None = None, boxes: np.ndarray | None = None,
              max_cells: int | None = None, progress: bool = False,
              precision: str = DEFAULT_PRECISION) -> "GridMap":
        """:meth:`SplatGrid.build` with the routing graph the grid answers on."""
        return super().build(positions, yaws, emb, lo, hi, cfg, boxes, max_cells, progress, router=router,
                             precision=precision)

    @classmethod
    def build_observed(cls, positions: np.ndarray, yaws: np.ndarray, obs, lo: np.ndarray, hi: np.ndarray,
                       router: Router, cfg: GridConfig | None = None, boxes: np.ndarray | None = None,
                       max_cells: int | None = None, progress: bool = False,
                       precision: str = DEFAULT_PRECISION) -> "GridMap":
        """The grid that localises: splat a capture's per-object observations
        (:class:`lamp_core.observations.Observations`) at their ranges, as VLMaps projects
        per-pixel features with depth. Each camera's image is split as its image-level mixture
        splits it: an observed object's share (its weight over the camera's total) goes to the
        one cell at its bearing and range (within ``cfg.range_m``); the background's share is
        spread evenly over the camera's frustum cells (its ground and facade embedding, each
        cell ``cell_m² / (range_m² · hfov / 2)`` of it: the cell's part of the frustum's area)."""
        cfg = cfg or GridConfig()
        if obs.num_cameras != len(positions):
            raise QueryError(f"observations of {obs.num_cameras} cameras for a capture of {len(positions)}",
                             code="NO_BASELINE")
        total = obs.background_weight + np.bincount(obs.camera, weights=obs.weight, minlength=obs.num_cameras)  # [N]
        total = np.maximum(total, 1e-12)
        sector = cfg.range_m ** 2 * math.radians(cfg.hfov_deg) / 2
        cam_w = (obs.background_weight / total) * (cfg.cell_m ** 2 / sector)  # [N]
        near = obs.range_m <= cfg.range_m
        xy = obs.points(positions, yaws)[near]
        pw = (obs.weight / total[obs.camera])[near]
        return super().build(positions, yaws, obs.background_vectors(), lo, hi, cfg, boxes, max_cells, progress,
                             cam_weight=cam_w, points=(xy, obs.item[near], pw, obs.items), router=router,
                             precision=precision)

    @staticmethod
    def bytes_per_cell(dim: int, precision: str = DEFAULT_PRECISION) -> int:
        """Bytes at rest of one observed cell: its vector at ``precision`` and its index."""
        return dim * np.dtype(precision_dtype(precision)).itemsize + GridMap.INDEX_BYTES

    def cell_bytes(self) -> int:
        return self.bytes_per_cell(self.dim, self.precision)

    def stored_vectors(self) -> np.ndarray:
        """The cells' vectors as stored at rest (``[C, d]`` at the storage precision)."""
        return self.emb.astype(precision_dtype(self.precision))

    def bytes_at_rest(self) -> int:
        """Observed cells (a vector at the storage precision + an int32 index each), the grid's
        corner, cell size and shape (4 × 8 bytes), and the routing graph's file."""
        if self._graph_bytes is None:
            self._graph_bytes = graph_file_nbytes(self.router.graph)
        return self.n_cells * self.cell_bytes() + 32 + self._graph_bytes

    def resident_nbytes(self) -> int:
        return resident_nbytes(self.router) + int(self.centres.nbytes + self.counts.nbytes)

    def ram_nbytes(self) -> int:
        """Everything held in RAM to answer (:func:`ram_nbytes`): cells, vectors, graph, caches."""
        return ram_nbytes(self)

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
                     dim: int, boxes=None, iters: int = 14,
                     precision: str = DEFAULT_PRECISION) -> tuple[GridConfig, int]:
    """Cell size and cell count of the grid whose bytes at rest equal ``target_bytes``
    (``fixed_bytes``: the routing graph and header) within one cell of vectors stored at
    ``precision`` (:meth:`GridMap.bytes_per_cell`): the coarsest cell size
    (log bisection between ``cfg.cell_m`` and the site's extent) whose grid still observes at
    least that many cells; :meth:`GridMap.build` keeps the most observed of them."""
    per = GridMap.bytes_per_cell(dim, precision)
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

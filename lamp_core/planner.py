"""Two-stage goal search over an implicit language map.

Coarse: evaluate the field at every sampled graph node (cached; each node turned to the
rig's headings) and at support points along the traversed edges, take the pose of highest
cosine similarity to the goal embedding and plan the shortest traversable route (Dijkstra
on the graph, the paths A* would find) over the *driven* graph: from the point of the graph
(a node or a point on a traversed edge) nearest the start to the point nearest the goal
(``lamp_core.driven``). The fine path is only the step from there to the goal.
Fine: sample candidate poses around that pose (kept near positions the robot visited),
take the best ``x_best``, then run Adam on a pose offset ``dx`` (x, y, yaw) maximising
``sim(F(x_best + dx), z) - λ·‖t_best - t‖`` (metres, λ = 5 as in the paper). The refined
goal stays within ``max_offset_from_visited_m`` of a visited position. Last, the goal moves
``approach_m`` along its camera's optical axis, towards what it sees (``approach_view``).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from .errors import QueryError
from .confidence import FOUND_CALIBRATION, FOUND_CALIBRATION_ATOMS, calibration_for, confidence, found_features  # noqa: F401
from .coarse import keyframe_memory, keyframe_scores, splat_grid, splat_region, turned
from .coarse_index import CoarseIndex, Scores, field_dim
from .driven import EdgeLocator, GraphPoint, Route, TreeDistances, nearer_end, route_between
from .fine import FineStage
from .mixture import SCORE_MIN_WEIGHT, best_component_scores, scoring_directions
from .planner_config import PlannerConfig
from .geometry import quat_to_matrix, yaw_from_camera_quat

if TYPE_CHECKING:  # pragma: no cover
    from .graph import TopoGraph


@dataclass
class Candidate:
    node: int
    pose: np.ndarray  # [7]
    score: float
    kappa: float


@dataclass
class QueryResult:
    goal_pose: np.ndarray  # [7] T_world_camera, xyzw
    goal_yaw: float
    goal_score: float
    goal_kappa: float
    goal_mean_cosine: float
    goal_node: int
    start_node: int
    candidates: list[Candidate]
    coarse_nodes: list[int]
    coarse_waypoints: np.ndarray  # [P, 3]
    coarse_length_m: float
    fine_poses: np.ndarray  # [M, 7]
    fine_length_m: float
    node_scores: np.ndarray  # [K] cosine of every sampled node to the goal
    timing_ms: dict[str, float] = field(default_factory=dict)
    confidence: float = 1.0
    """Calibrated probability (0–1) that the goal is on this map (see ``Planner.confidence``)."""
    found: bool = True
    """``confidence >= found_threshold``: False means "not on this map" (the goal is still the best guess)."""

    @property
    def length_m(self) -> float:
        return self.coarse_length_m + self.fine_length_m


ROUTE_CACHE_BYTES = 1 << 18
"""Bytes of Dijkstra trees (4 a node: the predecessors, :class:`TreeDistances`) a planner keeps, the
most recent start nodes' (at least one): 2 trees on a 32,000-node city level, 32 on a 2,000-node
campus; a level's resident bytes count the cache at this bound (:attr:`Planner.route_cache_reserve`).
A start inside an edge is one search of its own (:meth:`Planner.point_tree`), not cached. The bound
once was 256 trees of 12 bytes a node, which a city level's varied starts could grow to 98 MB."""
ROUTE_CACHE_MOST = 256
"""At most this many route trees a planner keeps, however small its graph."""
ADJ_EPS = 1e-9
"""Added to every edge length in the planner's Dijkstra graph (a zero-length edge still counts)."""


RANK_DECIMALS = 5
"""Scores are compared at this many decimals when nodes are ranked (ties by node id). The cameras
of one robot pose become nodes at one position with the same rig headings, so their scores are
equal up to float32 rounding, which differs between a batch's matrix product and one query's:
unrounded, a batched answer could name the twin node of the unbatched one."""


def rank_key(scores: np.ndarray) -> np.ndarray:
    """``scores`` rounded for ranking (see :data:`RANK_DECIMALS`)."""
    return np.round(np.asarray(scores, dtype=np.float64), RANK_DECIMALS)


class Planner:
    """Coarse + fine goal search on one level's map (field + sampled graph)."""

    def __init__(self, field_model, graph: "TopoGraph", node_mu: np.ndarray | None = None,
                 node_kappa: np.ndarray | None = None,
                 config: PlannerConfig | None = None, visited: np.ndarray | None = None,
                 rig_offsets: np.ndarray | list[float] | None = None,
                 found_calibration: dict[str, float] | None = None,
                 keyframes: tuple[np.ndarray, np.ndarray] | None = None, atoms: np.ndarray | None = None,
                 coarse_cache_dir: Any = None):
        self.field = field_model
        self.atoms = None if atoms is None or not len(atoms) else np.ascontiguousarray(atoms, dtype=np.float32)
        """The site atoms ``[A, d]`` (``lamp_core.atoms``) or None."""
        self.found_calibration = calibration_for(found_calibration, self.atoms)
        self.graph = graph
        self.config = config or PlannerConfig()
        self.dim = field_dim(field_model, graph.poses)
        # Node poses turned to H headings about world z; heading 0 is the stored pose.
        rig = np.asarray([0.0] if rig_offsets is None else rig_offsets, dtype=np.float64)
        self.rig_offsets = rig if rig.size and rig[0] == 0 else np.concatenate([[0.0], rig])  # [H], first 0
        self.heading_offsets = self._offsets(self.config.coarse_headings)
        self.node_pos = np.asarray(graph.poses[:, :3], dtype=np.float64)
        cfg = self.config
        self.index = CoarseIndex.build(field_model, graph, self.heading_offsets, cfg.edge_support_m,
                                       cfg.coarse_sketch_dims, cache_dir=coarse_cache_dir, node_mu=node_mu,
                                       node_kappa=node_kappa)
        """The field at every coarse pose (``lamp_core.coarse_index``; a cache file in ``coarse_cache_dir``)."""
        self.sup_pos, self.sup_edge, self.sup_arc = self.index.sup_pos, self.index.sup_edge, self.index.sup_arc
        self.set_mixture(SCORE_MIN_WEIGHT)
        self.splat = None
        if cfg.coarse_splat_cell_m > 0:
            mu_all = self.index.exact(np.arange(self.index.R))[0]  # transient: the grid keeps cell means only
            self.splat = splat_grid(cfg.coarse_splat_cell_m, cfg.coarse_splat_range_m,
                                    np.concatenate([self.heading_poses.reshape(-1, 7), self.sup_poses.reshape(-1, 7)]),
                                    mu_all, self.node_pos, self.sup_pos)
        self._node_tree: cKDTree | None = None  # built on first use (:meth:`nearest_node`): 1 MB on a city level
        self.locator = EdgeLocator(self.node_pos, graph.edges, graph.polylines)
        """Nearest points of the driven graph (nodes and edge polylines) for starts and goals."""
        self.kf_poses, self.kf_emb, self.kf_anchor = keyframe_memory(keyframes, self.dim, self.node_pos, self.sup_pos)
        pts = [self.node_pos] + [np.asarray(p, dtype=np.float64) for p in graph.polylines if len(p)]
        if visited is not None and len(visited):
            pts.append(np.asarray(visited, dtype=np.float64)[:, :3])
        self.visited = np.unique(np.concatenate(pts, 0).round(3), axis=0)
        self._visited_tree_xy = cKDTree(self.visited[:, :2])
        self.fine_stage = FineStage(field_model, self.visited, self._offsets)
        A = graph.adjacency(weighted=True, eps=ADJ_EPS)  # [K, K] edge lengths
        K = A.shape[0]
        # The graph plus a root (row K) whose two edges :meth:`point_tree` sets for each search. No
        # node reaches the root, so a search from a node is the graph's alone; and a start inside an
        # edge needs no copy of the graph per query (1.3 MB of temporaries on a city level).
        self._adj = csr_matrix((np.concatenate([A.data, [1.0, 1.0]]),
                                np.concatenate([A.indices, np.array([0, min(1, K - 1)], dtype=A.indices.dtype)]),
                                np.append(A.indptr, A.indptr[-1] + 2).astype(A.indptr.dtype)), shape=(K + 1, K + 1))
        self._root_lock = threading.Lock()
        self._sp_cache: OrderedDict[int, TreeDistances] = OrderedDict()
        self._sp_cache_most = max(1, min(ROUTE_CACHE_MOST, ROUTE_CACHE_BYTES // max(1, 4 * len(self.node_pos))))
        self.device = next(field_model.parameters()).device

    # ---------------------------------------------------------------- coarse (lamp_core.coarse)
    _turned = staticmethod(turned)

    @property
    def node_kappa(self) -> np.ndarray:
        """κ at every node's stored pose ``[K]``."""
        return self.index.node_kappa

    @property
    def heading_poses(self) -> np.ndarray:
        """``[K, H, 7]`` every node at every coarse heading (computed, not held)."""
        return self.index.node_heading_poses()

    @property
    def sup_poses(self) -> np.ndarray:
        """``[S, H, 7]`` every edge support point at every coarse heading (computed, not held)."""
        return self.index.support_poses()

    def exact_coarse_means(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The field at every coarse pose, ``(mu [K, H, d], kappa [K, H], sup_mu [S, H, d], sup_kappa [S, H])``:
        the exact form's own arrays, or all rows evaluated now (the sketch; evaluation and tests only)."""
        ix = self.index
        mu, kappa = ix.exact(np.arange(ix.R))
        n = ix.K * ix.H
        return (mu[:n].reshape(ix.K, ix.H, ix.dim), kappa[:n].reshape(ix.K, ix.H),
                mu[n:].reshape(ix.S, ix.H, ix.dim), kappa[n:].reshape(ix.S, ix.H))

    def splat_region(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The coarse poses near the goal's best splat cell, or None without a splat grid."""
        return None if self.splat is None else splat_region(self.splat, self.config.coarse_splat_range_m,
                                                            self.node_pos, self.sup_pos, z)

    def _offsets(self, n: int | None) -> np.ndarray:
        """Heading offsets (rad, first 0): ``n`` evenly spaced, or the rig's when None."""
        return self.rig_offsets if n is None else np.arange(n) * 2 * np.pi / n

    def set_mixture(self, min_weight: float) -> None:
        """The coarse caches of a mixture field (``components > 1``, ``lamp_core.mixture``): every
        component's direction at the node headings and support points, ``heading_mix [K, H, C, d]``
        and ``sup_mix [S, H, C, d]``, those below ``min_weight`` replaced by the pose's dominant one
        (None for a one-component field, or ``min_weight >= 1``: the dominant one alone, which the
        coarse index holds). The coarse stage scores a pose by its best component."""
        self.heading_mix = self.sup_mix = None
        if getattr(getattr(self.field, "cfg", None), "components", 1) <= 1 or min_weight >= 1.0:
            return
        for name, poses in (("heading_mix", self.heading_poses), ("sup_mix", self.sup_poses)):
            mu, _, w = self.field.predict_mixture(poses.reshape(-1, 7))
            mix = scoring_directions(mu, w, min_weight)
            setattr(self, name, mix.reshape(*poses.shape[:2], *mix.shape[1:]))

    def _coarse_scores(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Coarse scores of unit goals ``Z [d, B]`` (or ``[d]``): nodes ``[K, H, B]`` and support
        points ``[S, H, B]`` (a mixture field: the best component's; the sketch: exact at the best rows)."""
        sc = self.coarse_scores(Z if Z.ndim == 2 else Z[:, None])
        return (sc.HS, sc.SS) if Z.ndim == 2 else (sc.HS[:, :, 0], sc.SS[:, :, 0])

    def coarse_scores(self, Z: np.ndarray, cfgs: "list[PlannerConfig] | None" = None) -> Scores:
        """The coarse stage's :class:`~lamp_core.coarse_index.Scores` of unit goals ``Z [d, B]``. With
        ``cfgs`` (one per goal) the sketch re-ranks until each goal's top-k candidates, goal pose and
        splat region pick (:meth:`_coarse`) are all scored exactly."""
        if self.heading_mix is not None:
            HS, SS = best_component_scores(self.heading_mix, Z), best_component_scores(self.sup_mix, Z)
            B = Z.shape[1]
            return Scores(HS, SS, [{} for _ in range(B)], [0] * B, [True] * B, self.index)

        H = self.index.H

        def check(b: int, hs: np.ndarray, ss: np.ndarray, exact: np.ndarray) -> float | None:
            """The least score :meth:`_coarse` picks for goal ``b``, None when a pick was not re-ranked."""
            best_h = hs.argmax(1)
            sims = hs[np.arange(len(hs)), best_h]
            cfg = cfgs[b] if cfgs is not None else self.config
            chosen = self.top_candidates(sims, cfg.top_k)
            picks = [int(i) * H + int(best_h[i]) for i in chosen]
            region = self.splat_region(Z[:, b])
            if region is not None:
                pick_n = np.where(region[0], sims, -np.inf)
                if np.isfinite(pick_n).any():
                    g = int(np.argmax(rank_key(pick_n)))
                    picks.append(g * H + int(best_h[g]))
                ss = np.where(region[1][:, None], ss, -np.inf)
            if ss.size and np.isfinite(ss).any():
                j = int(np.argmax(ss))
                if ss.flat[j] >= sims[chosen[0]] or region is not None:
                    picks.append(hs.size + j)
            if not all(exact[p] for p in picks):
                return None
            return float(min(hs.flat[p] if p < hs.size else ss.flat[p - hs.size] for p in picks))

        return self.index.scores(Z, None if cfgs is None else check)

    def heading_similarities(self, z: np.ndarray) -> np.ndarray:
        """Cosine of every node at every heading to unit ``z``: ``[K, H]``."""
        return self._coarse_scores(z)[0]

    def node_similarities(self, goal: np.ndarray) -> np.ndarray:
        """Best cosine over the coarse headings at every node ``[K]``."""
        z = self.check_goal(goal)
        return self.heading_similarities(z).max(1)

    def check_goal(self, goal: np.ndarray) -> np.ndarray:
        """The goal embedding ``[d]`` as a unit float32 vector; QueryError if it cannot be one."""
        z = np.asarray(goal, dtype=np.float32).reshape(-1)
        if z.shape[0] != self.dim:
            raise QueryError(f"goal embedding has {z.shape[0]} values; this map's encoder has dimension {self.dim}",
                             code="WRONG_DIMENSION", pointer="/goal/embedding")
        if not np.all(np.isfinite(z)):
            raise QueryError("goal embedding has non-finite values", code="BAD_GOAL", pointer="/goal/embedding")
        n = float(np.linalg.norm(z))
        if n < 1e-8:
            raise QueryError("goal embedding is the zero vector", code="BAD_GOAL", pointer="/goal/embedding")
        return z / n

    def nearest_node(self, position: np.ndarray) -> int:
        if self._node_tree is None:
            self._node_tree = cKDTree(self.node_pos)
        return int(self._node_tree.query(np.asarray(position, dtype=np.float64)[:3])[1])

    def locate(self, position: np.ndarray) -> GraphPoint:
        """The point of the driven graph (a node, or a point on a traversed edge) nearest ``position``
        in the floor plane."""
        return self.locator.locate(position)

    def distance_to_map(self, position: np.ndarray) -> float:
        """Distance (m, floor plane) from ``position`` to what the robot drove: the graph's nodes and
        edge polylines and the traversal the map keeps."""
        xy = np.asarray(position, dtype=np.float64).reshape(-1)[:2]
        return min(self.locate(xy).distance_m, float(self._visited_tree_xy.query(xy)[0]))

    def route_points(self, a: GraphPoint, b: GraphPoint) -> Route:
        """The shortest driven route from graph point ``a`` to graph point ``b``; NO_VALID_ROUTE when
        they lie on parts of the graph that do not connect."""
        r = route_between(self.locator, self.graph.polylines, self.shortest_paths, self.route_polyline, a, b,
                          self.route, self.point_tree)
        if r is None:
            raise QueryError(f"no traversable route from ({a.point[0]:.1f}, {a.point[1]:.1f}) to "
                             f"({b.point[0]:.1f}, {b.point[1]:.1f}) on this level", code="NO_VALID_ROUTE")
        return r

    def edge_end(self, gp: GraphPoint) -> int:
        """The node at graph point ``gp``, or the end of its edge nearer along the edge."""
        if gp.node >= 0 or gp.edge < 0:
            return int(gp.node)
        return nearer_end(self.graph.edges, self.locator.lengths, gp.edge, gp.arc)

    def shortest_paths(self, start: int) -> tuple[TreeDistances, np.ndarray]:
        """Shortest traversed distance from ``start`` to every node (:class:`TreeDistances`, indexed
        by node) and the predecessor tree ``[K]``, the most recent start nodes' kept
        (:data:`ROUTE_CACHE_BYTES` in all).
        scipy's Dijkstra runs in C: about a millisecond on the campus map's 2000 nodes, 2.2 ms on a
        city level's 32,000, where networkx's pure-Python A* took tens of milliseconds per route; the
        paths are the same shortest paths."""
        hit = self._sp_cache.get(start)
        if hit is None:
            # The adjacency is symmetric by construction (``TopoGraph.adjacency``): as a directed graph it
            # gives the same distances and predecessors (checked on every 160th start of a city level and
            # every 10th of campus) without scipy symmetrising it on each call (3.6 -> 2.0 ms on a city level).
            _, pred = dijkstra(self._adj, directed=True, indices=int(start), return_predecessors=True)
            hit = TreeDistances(start, pred.astype(np.int32, copy=False)[:-1], self._path_weights)  # not the root
            while len(self._sp_cache) >= self._sp_cache_most:
                self._sp_cache.popitem(last=False)
            self._sp_cache[start] = hit
        else:
            self._sp_cache.move_to_end(start)
        return hit, hit.pred

    def point_tree(self, gp: GraphPoint) -> tuple[np.ndarray, np.ndarray, int]:
        """One Dijkstra from a point inside an edge: the graph plus a root (index K) joined to the edge's
        ends by the metres along it (+ :data:`ADJ_EPS`, as every edge). A start inside an edge took a
        search from each end (2 × 2 ms on a city level), and the route cache could not keep every
        start's trees within its bound. Returns ``(dist [K + 1], pred [K + 1], K)``."""
        A, K = self._adj, self._adj.shape[0] - 1
        u, v = (int(x) for x in self.graph.edges[gp.edge])  # u < v: the root's row stays sorted
        length = float(self.locator.lengths[gp.edge])
        with self._root_lock:  # the root's edges are this search's
            A.indices[-2:] = (u, v)
            A.data[-2:] = (gp.arc + ADJ_EPS, length - gp.arc + ADJ_EPS)
            dist, pred = dijkstra(A, directed=True, indices=K, return_predecessors=True)
        return dist, pred, K

    @property
    def route_cache_reserve(self) -> int:
        """Bytes the route cache may still grow by (its bound less what it holds)."""
        held = sum(int(t.pred.nbytes) for t in list(self._sp_cache.values()))
        return max(0, self._sp_cache_most * 4 * len(self.node_pos) - held)

    def _path_weights(self, nodes: list[int]) -> np.ndarray:
        """The Dijkstra graph's weights of the edges of a node path ``[len - 1]`` (the adjacency's own
        values: length + :data:`ADJ_EPS`)."""
        nv = np.asarray(nodes, dtype=np.int64)
        return self.graph.lengths[self.locator.edges_between(nv[:-1], nv[1:])] + ADJ_EPS

    def route(self, start: int, goal: int) -> list[int]:
        """Node sequence of a shortest traversable route from ``start`` to ``goal``."""
        path = self.shortest_paths(start)[0].path(goal)
        if path is None:
            raise QueryError(f"no traversable route from node {start} to node {goal} on this level",
                             code="NO_VALID_ROUTE")
        return path

    def route_polyline(self, nodes: list[int]) -> np.ndarray:
        """The driven points of a node route ``[P, 3]`` (:meth:`lamp_core.driven.EdgeLocator.node_route`)."""
        return self.locator.node_route(nodes)

    def top_candidates(self, sims: np.ndarray, k: int) -> list[int]:
        """The ``k`` best nodes by ``sims [K]``, each at least ``candidate_separation_m`` from the
        ones before (greedy non-maximum suppression, best first, ties by node id). Only the best
        few hundred nodes are sorted unless suppression needs more: a full sort of a city level's
        32,000 nodes cost 2.6 ms of a 26 ms query."""
        sep = self.config.candidate_separation_m
        sims = rank_key(sims)
        n = len(sims)
        m = min(n, max(64, 32 * k))
        while True:
            if m < n:
                t = np.partition(sims, n - m)[n - m]  # the m-th largest score
                top = np.flatnonzero(sims >= t)  # all its ties too, so the order is exactly the full sort's
                order = top[np.lexsort((top, -sims[top]))]
            else:
                order = np.argsort(-sims, kind="stable")
            chosen: list[int] = []
            for i in order:
                if all(np.linalg.norm(self.node_pos[i] - self.node_pos[j]) >= sep for j in chosen):
                    chosen.append(int(i))
                if len(chosen) >= k:
                    return chosen
            if m >= n:
                return chosen
            m = min(n, 8 * m)

    def best_coarse_score(self, z: np.ndarray) -> float:
        """The best score this planner's coarse stage can reach for unit ``z [d]``: nodes at the
        coarse headings, edge support points, and keyframes less ``keyframe_margin``."""
        best = float(self.heading_similarities(z).max())
        if len(self.sup_pos):
            best = max(best, float(self._coarse_scores(z)[1].max()))
        if self.config.keyframes and len(self.kf_emb):
            best = max(best, float(keyframe_scores(self.kf_emb, z).max()) - self.config.keyframe_margin)
        return best

    found_features = staticmethod(found_features)

    def confidence(self, hs: np.ndarray, ss: np.ndarray, z: np.ndarray) -> float:
        """Probability (0–1) that the goal ``z`` is on this map (``lamp_core.confidence``)."""
        return confidence(self.found_calibration, self.atoms, hs, ss, z)

    # ---------------------------------------------------------------- fine (lamp_core.fine)
    def near_visited(self, xyz: np.ndarray, max_offset: float) -> np.ndarray:
        return self.fine_stage.near_visited(xyz, max_offset)

    def approach_view(self, pose: np.ndarray, cfg: PlannerConfig) -> np.ndarray:
        return self.fine_stage.approach_view(pose, cfg)

    def _refine(self, Z: np.ndarray, x0: np.ndarray, steps: int, lr: float, lam: float) -> np.ndarray:
        return self.fine_stage.refine(Z, x0, steps, lr, lam)

    def _fine_batch(self, jobs: list) -> list[tuple[np.ndarray, float, float]]:
        return self.fine_stage.batch(jobs)

    # ---------------------------------------------------------------- query
    def query(self, goal: np.ndarray, start_pose: np.ndarray, config: PlannerConfig | None = None) -> QueryResult:
        """Answer one goal from one start (the batch of one of :meth:`query_batch`)."""
        res = self.query_batch([(goal, start_pose, config)])[0]
        if isinstance(res, BaseException):
            raise res
        return res

    def query_batch(self, items: "list[tuple[np.ndarray, np.ndarray, PlannerConfig | None]]"
                    ) -> list["QueryResult | Exception"]:
        """Answer several ``(goal, start_pose, config)`` queries together.

        The coarse stage scores every node and support point for all B goals as one matrix
        product; the fine stage runs one field pass (and one batched Adam pass) over the
        candidates of all B queries (:meth:`_fine_batch`). The answers are those of B calls of
        :meth:`query`: :meth:`query` is this with B = 1. A query that fails (bad goal, bad start,
        no route) gets its exception in its slot; the others are answered. ``timing_ms`` of
        each answer holds the batch's stage times (every query waited for them).
        """
        t0 = time.perf_counter()
        out: list = [None] * len(items)
        ok: list[tuple[int, np.ndarray, np.ndarray, PlannerConfig]] = []
        for i, (goal, start_pose, config) in enumerate(items):
            try:
                z = self.check_goal(goal)
                start = np.asarray(start_pose, dtype=np.float64).reshape(-1)
                if start.shape[0] != 7 or not np.all(np.isfinite(start)):
                    raise QueryError("start pose must be 7 finite numbers [tx,ty,tz,qx,qy,qz,qw]",
                                     code="BAD_POSE", pointer="/start/pose")
                ok.append((i, z, start, config or self.config))
            except Exception as e:  # noqa: BLE001 - this query fails alone
                out[i] = e
        if not ok:
            return out
        Z = np.stack([z for _, z, _, _ in ok], 1)  # [d, B]
        sc = self.coarse_scores(Z, [cfg for _, _, _, cfg in ok])
        HS, SS = sc.HS, sc.SS  # [K, H, B], [S, H, B]
        KS = keyframe_scores(self.kf_emb, Z) if len(self.kf_emb) else None  # [M, B]
        coarse = []
        for b, (i, z, start, cfg) in enumerate(ok):
            try:
                coarse.append((i, z, start, cfg, self._coarse(start, cfg, HS[:, :, b], SS[:, :, b], z,
                                                              None if KS is None else KS[:, b],
                                                              lambda row, b=b: sc.kappa(b, row))))
            except Exception as e:  # noqa: BLE001
                out[i] = e
        t1 = time.perf_counter()
        jobs, owners = [], []
        for c, (_, z, _, cfg, co) in enumerate(coarse):
            if cfg.fine:
                places = [(co["goal_node"], co["base_pose"])] + [(x.node, x.pose) for x in
                                                                  co["cands"][1:cfg.fine_places]]
                for node, base in places:
                    jobs.append((z, node, base, cfg))
                    owners.append(c)
        try:
            fine = self._fine_batch(jobs)
        except Exception:  # noqa: BLE001 - isolate: one failing job must not fail the batch
            fine = []
            for job in jobs:
                try:
                    fine.append(self._fine_batch([job])[0])
                except Exception as e:  # noqa: BLE001
                    fine.append(e)
        per_query: dict[int, list] = {}
        for c, f in zip(owners, fine):
            per_query.setdefault(c, []).append(f)
        t2 = time.perf_counter()
        timing = {"coarse": (t1 - t0) * 1e3, "fine": (t2 - t1) * 1e3}
        for c, (i, z, start, cfg, co) in enumerate(coarse):
            try:
                out[i] = self._finish(start, cfg, co, per_query.get(c), timing)
            except Exception as e:  # noqa: BLE001
                out[i] = e
        return out

    def _coarse(self, start: np.ndarray, cfg: PlannerConfig, hs: np.ndarray, ss: np.ndarray,
                z: np.ndarray, ks: np.ndarray | None = None, kappa: Any = None) -> dict:
        """The coarse stage of one query from its scores ``hs [K, H]`` (nodes), ``ss [S, H]`` (edge
        support points) and ``ks [M]`` (keyframes): goal node, base pose, route, top-k candidates,
        confidence. With a splat grid (and the goal ``z``), the goal pose is the best within the
        goal's splat region. ``kappa(row)``: κ of an index row (default: the index's)."""
        ix = self.index
        H, K = ix.H, len(self.node_pos)
        kappa = kappa or ix.row_kappa
        best_h = hs.argmax(1)
        sims = hs[np.arange(len(hs)), best_h]
        region = self.splat_region(z)
        pick_n, pick_s = (sims, ss) if region is None else \
            (np.where(region[0], sims, -np.inf), np.where(region[1][:, None], ss, -np.inf))
        goal_node = int(np.argmax(rank_key(pick_n)))
        row = goal_node * H + int(best_h[goal_node])
        base_pose = ix.row_poses(np.array([row]))[0]
        base_score = float(sims[goal_node])
        base_kappa = kappa(row)
        off_node = False  # the goal pose is not a node's (a support point's or a keyframe's)
        if len(self.sup_pos):
            j, jh = np.unravel_index(int(np.argmax(pick_s)), ss.shape)
            if pick_s[j, jh] > (base_score if np.isfinite(pick_n[goal_node]) else -np.inf):
                goal_node, off_node = self._support_end(int(j)), True
                row = (K + int(j)) * H + int(jh)
                base_pose = ix.row_poses(np.array([row]))[0]
                base_score, base_kappa = float(ss[j, jh]), kappa(row)
        if cfg.keyframes and ks is not None and len(ks):
            j = int(np.argmax(ks))
            if ks[j] > base_score + cfg.keyframe_margin:  # a pose the field smoothed away matches better
                a = int(self.kf_anchor[j])
                goal_node = a if a < K else self._support_end(a - K)
                base_kappa = kappa(a * H)  # the anchor at heading 0 (a support point's rows follow the nodes')
                base_pose, base_score, off_node = self.kf_poses[j], float(ks[j]), True
        top = self.top_candidates(sims, cfg.top_k)
        rows = np.array([i * H + int(best_h[i]) for i in top], dtype=np.int64)
        cands = [Candidate(i, p, float(sims[i]), kappa(int(r_))) for i, p, r_ in zip(top, ix.row_poses(rows), rows)]
        if off_node or cands[0].node != goal_node:
            cands = [Candidate(goal_node, base_pose.copy(), base_score, base_kappa)] + cands[: cfg.top_k - 1]
        return {"sims": sims, "goal_node": goal_node, "base_pose": base_pose,
                "base_score": base_score, "base_kappa": base_kappa, "cands": cands,
                "confidence": self.confidence(hs, ss, z)}

    def _support_end(self, j: int) -> int:
        """The end of support point ``j``'s edge nearer along the edge (the node it is reported by)."""
        return nearer_end(self.graph.edges, self.graph.lengths, int(self.sup_edge[j]), float(self.sup_arc[j]))

    def _finish(self, start: np.ndarray, cfg: PlannerConfig, co: dict, fine: list | None,
                timing: dict[str, float]) -> QueryResult:
        """Pick the best refined place (``fine``: per searched place ``(pose, score, κ)``), build
        the fine path and the result."""
        goal_node, cands, confidence = co["goal_node"], co["cands"], co["confidence"]
        if cfg.fine:
            for f in fine or []:
                if isinstance(f, BaseException):
                    raise f
            gpose, gscore, gkappa = fine[0]
            for c, (p_, s_, k_) in zip(cands[1:cfg.fine_places], fine[1:]):  # the best refined pose wins
                if s_ > gscore:
                    gpose, gscore, gkappa = p_, s_, k_
                    goal_node = c.node
        else:
            gpose, gscore, gkappa = co["base_pose"].copy(), co["base_score"], co["base_kappa"]
        gpose = self.approach_view(gpose, cfg)  # the score and κ stay those of the viewing pose
        # Coarse path: over the driven graph, from its point nearest the start to its point nearest
        # the goal. Fine path: from there to the goal (the approach step and the offset from the graph).
        s_pt, g_pt = self.locate(start[:3]), self.locate(gpose[:3])
        r = self.route_points(s_pt, g_pt)
        waypoints = np.concatenate([start[None, :3], r.points], 0)
        coarse_len = float(np.linalg.norm(np.diff(waypoints[:, :2], axis=0), axis=1).sum())  # floor plane
        nodes = r.nodes
        start_node = nodes[0] if nodes else self.edge_end(s_pt)
        yaw1 = float(yaw_from_camera_quat(gpose[3:]))
        d_end = np.diff(waypoints[:, :2], axis=0)
        moving = np.linalg.norm(d_end, axis=1) > 1e-6
        yaw0 = float(np.arctan2(d_end[moving][-1, 1], d_end[moving][-1, 0])) if moving.any() else yaw1
        fine_poses, fine_len = self.fine_stage.path(g_pt.point, gpose, yaw0, yaw1, cfg.fine_path_points)
        from .vmf import mean_cosine

        mc = float(mean_cosine(torch.tensor([gkappa], dtype=torch.float64), self.dim)[0])
        return QueryResult(
            goal_pose=gpose, goal_yaw=yaw1, goal_score=gscore, goal_kappa=gkappa, goal_mean_cosine=mc,
            goal_node=goal_node, start_node=int(start_node), candidates=cands, coarse_nodes=list(nodes),
            coarse_waypoints=waypoints, coarse_length_m=coarse_len, fine_poses=fine_poses, fine_length_m=fine_len,
            node_scores=co["sims"], timing_ms=dict(timing),
            confidence=confidence, found=bool(confidence >= cfg.found_threshold),
        )


def camera_pitch(q: np.ndarray) -> np.ndarray:
    """Downward tilt (rad) of an OpenCV camera's optical axis."""
    fwd = quat_to_matrix(q)[..., :, 2]
    return -np.arcsin(np.clip(fwd[..., 2], -1, 1))

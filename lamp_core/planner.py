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

import math
import time
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from .config import require, require_nonneg, require_positive
from .errors import QueryError
from .atoms import atom_match
from .driven import EdgeLocator, GraphPoint, Route, route_between
from .gridmap import GridConfig, SplatGrid
from .geometry import (camera_quat_from_yaw, canonicalize_quat, quat_to_matrix, step_along_view,
                       yaw_from_camera_quat)

if TYPE_CHECKING:  # pragma: no cover
    from .graph import TopoGraph


@dataclass(frozen=True)
class PlannerConfig:
    lambda_dist: float = 5.0
    """Weight of the distance penalty in the fine stage (paper: 5), per metre of offset from
    ``x_best``. (Per unit of normalised position — 170 m on the campus site — the
    refinement wandered to extrapolated poses: campus success fell from 46% to 34%.)"""
    n_candidates: int = 96
    """Candidate poses sampled around the coarse goal node in the fine stage."""
    candidate_radius_m: float = 4.0
    """Radius (m) around the coarse goal node in which candidates are sampled."""
    candidate_yaws: int | None = None
    """Candidate headings per sampled position: the coarse goal's heading turned by multiples
    of 2π/candidate_yaws; None turns it by the rig's heading offsets (see ``coarse_headings``)."""
    refine_top: int = 2
    """How many of the best candidates are refined by Adam (in one batch)."""
    refine_steps: int = 0
    """Adam steps of the fine stage after the sampled local search (the paper's gradient ascent on
    ``sim − λ·dist``). Default 0: measured on the small site (seed 0, tuning), 15 steps at lr 0.03
    moved the pose ≤ 1.5 cm and changed no success, yet took 24 of 28 ms; the sampled candidates
    alone gave the whole gain (large objects 60% → 70%) in 4 ms. See benchmarks/results/fine_stage_*."""
    refine_lr: float = 0.03
    """Adam learning rate (metres for the position offset, radians for the yaw offset)."""
    max_offset_from_visited_m: float = 2.0
    """The refined and the approached goal are kept within this distance of a position the robot visited."""
    approach_m: float = 2.0
    """The fine stage's last step (runs with ``fine`` on or off): the goal moves this far (m, on the
    floor plane) along its camera's optical axis, towards what that camera sees best, and stays
    within ``max_offset_from_visited_m`` of a visited position. The pose that scored best is where
    the target is seen from, not where it is; the target lies ahead of it. (The grid baselines go
    the same 2 m from their route's end towards their best cell.) 0: the goal is the viewing pose.
    Measured on the tuning seed (campus seed 0, benchmarks/results/approach_campus_seed0.md):
    median goal distance on successes, large 5.38 → 3.42 m, small 4.90 → 2.99 m, success unchanged;
    letting the field choose how far along the ray (best cosine at 0–3 m) gave only 4.67 / 4.06 m:
    it extrapolates off the driven line."""
    top_k: int = 5
    """Number of candidate goals returned (distinct places, see ``candidate_separation_m``)."""
    candidate_separation_m: float = 3.0
    """Top-k candidate goals are at least this far apart (non-maximum suppression)."""
    fine: bool = False
    """Run the field search of the fine stage (sampled local search around the coarse goal, then
    ``refine_steps`` of Adam); when False the viewing pose is the coarse stage's best pose (a node,
    edge support point or keyframe at a rig heading). Either way ``approach_m`` follows. Off by default: on the tuning seed it gained no success and no consistent goal
    distance (campus: SR easy 62.5% → 60%, hard 30% → 27.5%, median GDist easy +4%, hard −5%;
    small with the grid field: easy 65% → 60%), at 5–20× the query time; see
    benchmarks/results/tune_small_seed0.md and tune_campus_seed0.md."""
    fine_places: int = 1
    """How many of the best distinct coarse places (the top-k candidates, best first) the fine stage
    searches around; the best refined pose over all of them wins and the route goes to its place."""
    found_threshold: float = 0.5
    """``found`` is ``confidence >= found_threshold`` ("not on this map" below it); per query."""
    fine_path_points: int = 6
    """Poses in the fine path from the coarse goal node to the refined goal."""
    seed: int = 0
    """Seed of candidate sampling (queries are deterministic)."""
    edge_support_m: float = 2.0
    """The coarse stage also scores the field at points this far apart along every traversed
    edge polyline (positions the robot drove between nodes, already in the bundle), so a goal
    between sparse nodes is found; 0 scores the nodes only, as in the paper. Fixed at load."""
    coarse_headings: int | None = None
    """The coarse stage evaluates the field at every node turned to several headings about
    world z (the node's own first) and scores the node by the best: the field can look where
    the node's camera did not. None (default) uses the capture rig's heading offsets recorded
    in the bundle (four cameras 90° apart: 0, 90, 180, 270°), so that only headings a camera
    really looked along are asked: measured on the campus site, 8 evenly spaced headings (45°
    apart, half of them never seen) dropped coarse success from 15% to 5%. An integer forces
    that many evenly spaced headings; 1 uses the node poses as stored. Fixed at load (cached)."""

    coarse_splat_cell_m: float = 0.0
    """Cell (m) of a grid onto which the field's outputs at every coarse pose (nodes × headings, edge
    support points) are splatted at load time, each over the cells in its view up to
    ``coarse_splat_range_m`` (mean embedding per cell, as the grid baseline does with capture
    embeddings; no occlusion: the bundle holds no buildings). A query then looks where its best
    cell is and takes the best coarse pose within ``coarse_splat_range_m`` of it, instead of the
    best pose anywhere: a pose that sees the target from afar no longer wins. 0: off. Fixed at load."""
    coarse_splat_range_m: float = 10.0
    """Splat range (m) and radius around the best cell in which the goal pose is chosen."""
    keyframes: bool = True
    """Score the bundle's keyframe memory (the capture poses the field fits worst, with their own
    embeddings; ``lamp_core.keyframes``) beside the field in the coarse stage, when it has one."""
    keyframe_margin: float = 0.0
    """A keyframe becomes the goal when its embedding's cosine to the goal exceeds the field's best
    coarse score by more than this."""

    def __post_init__(self) -> None:
        require_nonneg(self, "lambda_dist", "max_offset_from_visited_m", "candidate_separation_m",
                       "edge_support_m", "coarse_splat_cell_m", "approach_m")
        require_positive(self, "coarse_splat_range_m")
        require_positive(self, "candidate_radius_m", "refine_lr")
        require(isinstance(self.found_threshold, (int, float)) and 0.0 <= self.found_threshold <= 1.0,
                "PlannerConfig", "found_threshold", self.found_threshold, "must be a number in [0, 1]")
        for f in ("n_candidates", "refine_top", "top_k", "fine_path_points", "fine_places"):
            v = getattr(self, f)
            require(isinstance(v, int) and v >= 1, "PlannerConfig", f, v, "must be an integer >= 1")
        for f in ("candidate_yaws", "coarse_headings"):
            v = getattr(self, f)
            require(v is None or (isinstance(v, int) and v >= 1), "PlannerConfig", f, v,
                    "must be None or an integer >= 1")
        require(isinstance(self.refine_steps, int) and self.refine_steps >= 0, "PlannerConfig",
                "refine_steps", self.refine_steps, "must be an integer >= 0")

    def replace(self, **kw) -> "PlannerConfig":
        d = asdict(self)
        unknown = set(kw) - set(d)
        if unknown:
            raise QueryError(f"unknown planner option(s) {sorted(unknown)}", code="BAD_OPTIONS")
        d.update({k: v for k, v in kw.items() if v is not None})
        return PlannerConfig(**d)


FOUND_CALIBRATION: dict[str, float] = {"b": -2.328, "w_max": 3.164, "w_prom": 0.626}
"""Logistic weights of ``Planner.confidence`` for a bundle without site atoms (bias ``b``, best score
``w_max``, prominence ``w_prom``); fitted by benchmarks/calibrate_found.py on seed 0 (the tuning seed)
of the simulated sites."""
FOUND_CALIBRATION_ATOMS: dict[str, float] = {"b": -2.935, "w_max": -1.681, "w_prom": 0.150, "w_atom": 10.099}
"""The same with the best site-atom match (``w_atom``, ``lamp_core.atoms``), for bundles with site atoms;
fitted with ``--atoms`` on the tuning seeds campus 0 and 4 and small 0. Each of those sites held out in
turn (fit on the other two): AUC 0.711 / 0.771 / 0.811 against 0.648 / 0.708 / 0.671 without the atom
feature (benchmarks/results/found_calibration_atoms.md)."""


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


def _qmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of xyzw quaternions ``[..., 4]``."""
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], -1)


def _yaw_quat(a: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(a)
    return torch.stack([z, z, torch.sin(a / 2), torch.cos(a / 2)], -1)


def _np_yaw_quat(a: np.ndarray) -> np.ndarray:
    z = np.zeros_like(a)
    return np.stack([z, z, np.sin(a / 2), np.cos(a / 2)], -1)


def _np_qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return _qmul(torch.from_numpy(np.asarray(a, np.float64)), torch.from_numpy(np.asarray(b, np.float64))).numpy()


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

    def __init__(self, field_model, graph: "TopoGraph", node_mu: np.ndarray, node_kappa: np.ndarray,
                 config: PlannerConfig | None = None, visited: np.ndarray | None = None,
                 rig_offsets: np.ndarray | list[float] | None = None,
                 found_calibration: dict[str, float] | None = None,
                 keyframes: tuple[np.ndarray, np.ndarray] | None = None, atoms: np.ndarray | None = None):
        self.field = field_model
        self.atoms = None if atoms is None or not len(atoms) else np.ascontiguousarray(atoms, dtype=np.float32)
        """The site atoms ``[A, d]`` (``lamp_core.atoms``) or None."""
        if self.atoms is not None:
            cal = found_calibration or FOUND_CALIBRATION_ATOMS
        else:  # without atoms, a calibration that needs them falls back to the coarse scores alone
            cal = found_calibration if found_calibration and "w_atom" not in found_calibration else FOUND_CALIBRATION
        self.found_calibration = dict(cal)
        self.graph = graph
        self.config = config or PlannerConfig()
        self.node_mu = np.ascontiguousarray(node_mu, dtype=np.float32)  # [K, d] at the stored poses
        self.node_kappa = np.asarray(node_kappa, dtype=np.float32)  # [K]
        self.dim = int(self.node_mu.shape[1])
        # Node poses turned to H headings about world z: [K, H, 7]; heading 0 is the stored pose.
        rig = np.asarray([0.0] if rig_offsets is None else rig_offsets, dtype=np.float64)
        self.rig_offsets = rig if rig.size and rig[0] == 0 else np.concatenate([[0.0], rig])  # [H], first 0
        self.heading_offsets = self._offsets(self.config.coarse_headings)
        h = len(self.heading_offsets)
        self.heading_poses = self._turned(graph.poses, self.heading_offsets)
        if h > 1:
            mu_h, k_h = field_model.predict(self.heading_poses.reshape(-1, 7))
            self.heading_mu = mu_h.reshape(len(graph.poses), h, self.dim)  # [K, H, d]
            self.heading_kappa = k_h.reshape(len(graph.poses), h)  # [K, H]
            self.heading_mu[:, 0] = self.node_mu
            self.heading_kappa[:, 0] = self.node_kappa
        else:
            self.heading_mu = self.node_mu[:, None, :]
            self.heading_kappa = self.node_kappa[:, None]
        self.node_pos = np.asarray(graph.poses[:, :3], dtype=np.float64)
        self._init_support(self.config.edge_support_m, h)
        self.splat = self._init_splat(self.config)
        self._node_tree = cKDTree(self.node_pos)
        self.locator = EdgeLocator(self.node_pos, graph.edges, graph.polylines)
        """Nearest points of the driven graph (nodes and edge polylines) for starts and goals."""
        self._init_keyframes(keyframes)
        pts = [self.node_pos] + [np.asarray(p, dtype=np.float64) for p in graph.polylines if len(p)]
        if visited is not None and len(visited):
            pts.append(np.asarray(visited, dtype=np.float64)[:, :3])
        self.visited = np.unique(np.concatenate(pts, 0).round(3), axis=0)
        self._visited_tree = cKDTree(self.visited)
        self._visited_tree_xy = cKDTree(self.visited[:, :2])
        self._adj = graph.adjacency(weighted=True, eps=1e-9)  # [K, K] edge lengths
        self._edge_index = graph.edge_lookup()
        self._sp_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.device = next(field_model.parameters()).device

    def _init_support(self, spacing: float, h: int) -> None:
        """Points every ``spacing`` m along each edge polyline (ends excluded) and the field there.

        ``sup_pos [S, 3]``, ``sup_edge [S]``, ``sup_arc [S]`` (distance from the edge's ``u``
        along its polyline), ``sup_mu [S, H, d]``, ``sup_kappa [S, H]``, ``sup_poses [S, H, 7]``.
        """
        pos, edge, arc = [], [], []
        if spacing > 0:
            for e, pl in enumerate(self.graph.polylines):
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
            self.sup_pos = np.zeros((0, 3))
            self.sup_edge = np.zeros(0, dtype=np.int64)
            self.sup_arc = np.zeros(0)
            self.sup_mu = np.zeros((0, h, self.dim), np.float32)
            self.sup_kappa = np.zeros((0, h), np.float32)
            self.sup_poses = np.zeros((0, h, 7))
            return
        self.sup_pos = np.concatenate(pos)
        self.sup_edge = np.concatenate(edge)
        self.sup_arc = np.concatenate(arc)
        # Orientation: that of the edge's first node (a heading a camera really looked along).
        q_u = self.graph.poses[self.graph.edges[self.sup_edge, 0], 3:]
        base = np.concatenate([self.sup_pos, q_u], 1)
        self.sup_poses = self._turned(base, self.heading_offsets)
        mu, k = self.field.predict(self.sup_poses.reshape(-1, 7))
        self.sup_mu = mu.reshape(len(base), h, self.dim)
        self.sup_kappa = k.reshape(len(base), h)

    def _init_keyframes(self, keyframes: tuple[np.ndarray, np.ndarray] | None) -> None:
        """``kf_poses [M, 7]``, ``kf_emb [M, d]`` and ``kf_anchor [M]``: the coarse pose each keyframe is
        reached through (nearest in the floor plane; ``< K``: that node, else support point ``a - K``)."""
        if keyframes is None or not len(keyframes[0]):
            self.kf_poses, self.kf_emb = np.zeros((0, 7)), np.zeros((0, self.dim), np.float32)
            self.kf_anchor = np.zeros(0, dtype=np.int64)
            return
        poses, emb = (np.asarray(a) for a in keyframes)
        if emb.ndim != 2 or emb.shape[1] != self.dim or poses.shape != (len(emb), 7):
            raise ValueError(f"keyframes must be poses [M, 7] and embeddings [M, {self.dim}], "
                             f"got {poses.shape} and {emb.shape}")
        self.kf_poses = np.asarray(poses, dtype=np.float64)
        self.kf_emb = np.ascontiguousarray(emb, dtype=np.float32)
        anchors = np.concatenate([self.node_pos[:, :2], self.sup_pos[:, :2]], 0)
        self.kf_anchor = cKDTree(anchors).query(self.kf_poses[:, :2])[1].astype(np.int64)

    def _init_splat(self, cfg: PlannerConfig):
        """The load-time splat grid of the coarse poses' field outputs (see ``coarse_splat_cell_m``)."""
        if cfg.coarse_splat_cell_m <= 0:
            return None
        poses = np.concatenate([self.heading_poses.reshape(-1, 7), self.sup_poses.reshape(-1, 7)], 0)
        mu = np.concatenate([self.heading_mu.reshape(-1, self.dim), self.sup_mu.reshape(-1, self.dim)], 0)
        pad = cfg.coarse_splat_range_m
        lo, hi = self.node_pos.min(0) - pad, self.node_pos.max(0) + pad
        if len(self.sup_pos):
            lo, hi = np.minimum(lo, self.sup_pos.min(0) - pad), np.maximum(hi, self.sup_pos.max(0) + pad)
        gcfg = GridConfig(cell_m=cfg.coarse_splat_cell_m, range_m=cfg.coarse_splat_range_m, occlusion=False)
        return SplatGrid.build(poses[:, :3], yaw_from_camera_quat(poses[:, 3:]), mu, lo, hi, gcfg)

    def splat_region(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Masks ``([K] nodes, [S] support points)`` of the coarse poses within range of the goal's
        best splat cell (the nearest node alone when none is), or None without a splat grid."""
        if self.splat is None:
            return None
        tgt = self.splat.centres[int(np.argmax(self.splat.emb @ z))]
        r = self.config.coarse_splat_range_m
        dn = np.linalg.norm(self.node_pos[:, :2] - tgt, axis=1)
        ds = np.linalg.norm(self.sup_pos[:, :2] - tgt, axis=1) if len(self.sup_pos) else np.zeros(0)
        mn, ms = dn <= r, ds <= r
        if not mn.any() and not ms.any():
            mn[int(np.argmin(dn))] = True
        return mn, ms

    # ---------------------------------------------------------------- coarse
    def _offsets(self, n: int | None) -> np.ndarray:
        """Heading offsets (rad, first 0): ``n`` evenly spaced, or the rig's when None."""
        return self.rig_offsets if n is None else np.arange(n) * 2 * np.pi / n

    @staticmethod
    def _turned(poses: np.ndarray, dyaw: np.ndarray) -> np.ndarray:
        """``[K, 7]`` poses -> ``[K, H, 7]`` turned by each of ``dyaw [H]`` about world z."""
        h = len(dyaw)
        q = _np_qmul(np.repeat(_np_yaw_quat(dyaw)[None], len(poses), 0), np.repeat(poses[:, None, 3:], h, 1))
        out = np.repeat(poses[:, None, :], h, 1).copy()
        out[..., 3:] = canonicalize_quat(q)
        return out

    def heading_similarities(self, z: np.ndarray) -> np.ndarray:
        """Cosine of every node at every heading to unit ``z``: ``[K, H]``."""
        return self.heading_mu @ z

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
                          self.route)
        if r is None:
            raise QueryError(f"no traversable route from ({a.point[0]:.1f}, {a.point[1]:.1f}) to "
                             f"({b.point[0]:.1f}, {b.point[1]:.1f}) on this level", code="NO_VALID_ROUTE")
        return r

    def edge_end(self, gp: GraphPoint) -> int:
        """The node at graph point ``gp``, or the end of its edge nearer along the edge."""
        if gp.node >= 0 or gp.edge < 0:
            return int(gp.node)
        u, v = (int(x) for x in self.graph.edges[gp.edge])
        return u if gp.arc <= float(self.locator.lengths[gp.edge]) - gp.arc else v

    def shortest_paths(self, start: int) -> tuple[np.ndarray, np.ndarray]:
        """Shortest traversed distance from ``start`` to every node and the predecessor tree
        (``[K]``, ``[K]``), cached per start node. scipy's Dijkstra runs in C: on the campus
        map's 2000 nodes it answers in about a millisecond, where networkx's pure-Python A*
        took tens of milliseconds per route; the paths are the same shortest paths."""
        hit = self._sp_cache.get(start)
        if hit is None:
            dist, pred = dijkstra(self._adj, directed=False, indices=int(start), return_predecessors=True)
            hit = (dist, pred)
            if len(self._sp_cache) >= 256:
                self._sp_cache.clear()
            self._sp_cache[start] = hit
        return hit

    def route(self, start: int, goal: int) -> list[int]:
        """Node sequence of a shortest traversable route from ``start`` to ``goal``."""
        dist, pred = self.shortest_paths(start)
        if not np.isfinite(dist[goal]):
            raise QueryError(f"no traversable route from node {start} to node {goal} on this level",
                             code="NO_VALID_ROUTE")
        path = [int(goal)]
        while path[-1] != start:
            path.append(int(pred[path[-1]]))
        return path[::-1]

    def route_polyline(self, nodes: list[int]) -> np.ndarray:
        n = self.graph.num_nodes
        pts = [self.node_pos[nodes[0]][None]]
        for a, b in zip(nodes[:-1], nodes[1:]):
            e = self._edge_index[min(a, b) * n + max(a, b)]
            pts.append(self.graph.polyline(e, a)[1:])
        return np.concatenate(pts, 0)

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
            best = max(best, float((self.sup_mu @ z).max()))
        if self.config.keyframes and len(self.kf_emb):
            best = max(best, float((self.kf_emb @ z).max()) - self.config.keyframe_margin)
        return best

    @staticmethod
    def found_features(hs: np.ndarray, ss: np.ndarray) -> tuple[float, float]:
        """The inputs of :meth:`confidence` from one query's coarse scores ``hs`` (nodes × headings)
        and ``ss`` (edge support points × headings): the best score and the peak's prominence
        ``(max − q99) / std`` over all of them."""
        s = np.concatenate([hs.ravel(), ss.ravel()])
        mx = float(s.max())
        k = int(0.99 * (len(s) - 1))
        return mx, (mx - float(np.partition(s, k)[k])) / max(float(s.std()), 1e-6)

    def confidence(self, hs: np.ndarray, ss: np.ndarray, z: np.ndarray) -> float:
        """Probability (0–1) that the goal ``z`` is on this map, from the coarse scores of one query
        and, when the bundle has site atoms, how well ``z`` matches its best atom.

        A present target stands out of the rest of the map; an absent one's best pose is one of many
        alike, and matches no recurring component of the site's views well. A logistic model of
        :meth:`found_features` (and :func:`lamp_core.atoms.atom_match`) gives the probability; its
        weights (``found_calibration`` in the bundle, else ``FOUND_CALIBRATION_ATOMS`` with atoms,
        ``FOUND_CALIBRATION`` without) were fitted on the simulator's tuning seeds (see
        ``benchmarks/calibrate_found.py``).
        """
        mx, prom = self.found_features(hs, ss)
        w = self.found_calibration
        logit = w["b"] + w["w_max"] * mx + w["w_prom"] * prom
        if "w_atom" in w:  # only with atoms (see __init__)
            logit += w["w_atom"] * atom_match(self.atoms, z)
        return float(1.0 / (1.0 + math.exp(-max(min(logit, 50.0), -50.0))))

    # ---------------------------------------------------------------- fine
    def _fine_candidates(self, node: int, base: np.ndarray, cfg: PlannerConfig) -> np.ndarray:
        """Candidate poses ``[C, 7]`` around ``base`` (the best-heading pose of coarse goal ``node``)."""
        rng = np.random.default_rng(cfg.seed + node)
        # Candidate positions: uniform in a disc at the node's height, kept near visited positions.
        n = cfg.n_candidates
        r = cfg.candidate_radius_m * np.sqrt(rng.random(n))
        a = rng.random(n) * 2 * np.pi
        pos = np.repeat(base[None, :3], n, 0)
        pos[:, 0] += r * np.cos(a)
        pos[:, 1] += r * np.sin(a)
        d, _ = self._visited_tree.query(pos)
        pos = pos[d <= cfg.max_offset_from_visited_m]
        pos = np.concatenate([base[None, :3], pos], 0)
        # Headings: the node's own orientation rotated about world z.
        dyaw = self._offsets(cfg.candidate_yaws)
        nyaw = len(dyaw)
        quats = _np_qmul(_np_yaw_quat(dyaw), np.repeat(base[None, 3:], nyaw, 0))  # [Y, 4]
        P = np.concatenate([np.repeat(pos, nyaw, 0), np.tile(quats, (len(pos), 1))], 1)  # [C, 7]
        P[:, 3:] = canonicalize_quat(P[:, 3:])
        return P

    def _scores(self, poses: list[np.ndarray], goals: list[np.ndarray], with_kappa: bool = False):
        """One field pass over the poses of every job (``poses[j] [N_j, 7]``); per job, the cosine
        of each pose to the job's goal ``goals[j] [d]`` (and, with ``with_kappa``, κ): lists of ``[N_j]``."""
        sizes = [len(p) for p in poses]
        with torch.inference_mode():
            mu, logk = self.field(torch.as_tensor(np.concatenate(poses), dtype=torch.float32, device=self.device))
            s = [(m @ torch.as_tensor(z, device=self.device)).cpu().numpy()
                 for m, z in zip(torch.split(mu, sizes), goals)]
            if not with_kappa:
                return s
            return s, [k.cpu().numpy() for k in torch.split(torch.exp(logk), sizes)]

    def _fine_batch(self, jobs: list[tuple[np.ndarray, int, np.ndarray, PlannerConfig]]
                    ) -> list[tuple[np.ndarray, float, float]]:
        """The fine stage of several ``(z, node, base, cfg)`` jobs at once: one field pass over all
        candidates of all jobs, one (batched) Adam refinement per group of equal refinement
        settings, one field pass over all refined poses. Per job: ``(pose [7], score, κ)``."""
        if not jobs:
            return []
        goals = [j[0] for j in jobs]
        cands = [self._fine_candidates(node, base, cfg) for _, node, base, cfg in jobs]
        x0 = [P[np.argsort(-s)[: cfg.refine_top]]  # [B_j, 7] the best candidates of job j
              for P, s, (*_, cfg) in zip(cands, self._scores(cands, goals), jobs)]
        xs = [x.copy() for x in x0]
        groups: dict[tuple, list[int]] = {}
        for i, (_, _, _, cfg) in enumerate(jobs):
            if cfg.refine_steps > 0:
                groups.setdefault((cfg.refine_steps, cfg.refine_lr, cfg.lambda_dist), []).append(i)
        for (steps, lr, lam), idx in groups.items():
            Zr = np.repeat(np.stack([jobs[i][0] for i in idx]), [len(x0[i]) for i in idx], 0)
            out = self._refine(Zr, np.concatenate([x0[i] for i in idx]), steps, lr, lam)
            for i, x in zip(idx, np.split(out, np.cumsum([len(x0[i]) for i in idx])[:-1])):
                xs[i] = x
        for x, (*_, cfg) in zip(xs, jobs):  # keep the refined goals near visited positions
            x[:, :3] = self.near_visited(x[:, :3], cfg.max_offset_from_visited_m)
        out = []
        for x, s, k in zip(xs, *self._scores(xs, goals, with_kappa=True)):
            j = int(np.argmax(s))
            out.append((x[j], float(s[j]), float(k[j])))
        return out

    def near_visited(self, xyz: np.ndarray, max_offset: float) -> np.ndarray:
        """Positions ``xyz [N, 3]`` pulled back to within ``max_offset`` m of a visited position."""
        xyz = np.array(xyz, dtype=np.float64)
        d, idx = self._visited_tree.query(xyz)
        far = d > max_offset
        if far.any():
            v = self.visited[idx[far]]
            xyz[far] = v + (xyz[far] - v) * (max_offset / d[far])[:, None]
        return xyz

    def approach_view(self, pose: np.ndarray, cfg: PlannerConfig) -> np.ndarray:
        """``pose [7]`` moved ``cfg.approach_m`` along its optical axis on the floor plane (same
        orientation and height), kept within ``cfg.max_offset_from_visited_m`` of a visited position."""
        if cfg.approach_m <= 0:
            return np.array(pose, dtype=np.float64)
        out = step_along_view(pose, cfg.approach_m)
        out[:3] = self.near_visited(out[None, :3], cfg.max_offset_from_visited_m)[0]
        return out

    @staticmethod
    def _fine_path(origin: np.ndarray, gpose: np.ndarray, yaw0: float, yaw1: float, n: int
                   ) -> tuple[np.ndarray, float]:
        """The fine path ``[n, 7]`` (level camera poses, the last exactly ``gpose``) on the straight
        line from the graph point ``origin [3]`` to the goal, heading turning from ``yaw0`` (the
        route's arrival heading) to ``yaw1``; and its length."""
        t = np.linspace(0.0, 1.0, n)[:, None]
        pts = np.asarray(origin, dtype=np.float64)[None, :3] * (1 - t) + np.asarray(gpose)[None, :3] * t
        dyaw = math.remainder(yaw1 - yaw0, 2 * math.pi)
        poses = np.zeros((n, 7))
        poses[:, :3] = pts
        poses[:, 3:] = camera_quat_from_yaw(yaw0 + t[:, 0] * dyaw)
        poses[-1] = gpose
        return poses, float(np.linalg.norm(np.asarray(gpose)[:2] - np.asarray(origin)[:2]))

    def _refine(self, Z: np.ndarray, x0: np.ndarray, steps: int, lr: float, lam: float) -> np.ndarray:
        """Adam on ``(dx, dy, dyaw)`` of every row of ``x0 [R, 7]``, maximising ``sim(F(x), Z[r]) −
        λ·‖dt‖`` for the row's own goal ``Z [R, d]``. The loss is a sum of per-row terms and Adam
        is elementwise, so rows are optimised independently: batching changes no answer."""
        dev = self.device
        t0 = torch.as_tensor(x0[:, :3], dtype=torch.float32, device=dev)
        q0 = torch.as_tensor(x0[:, 3:], dtype=torch.float32, device=dev)
        zt = torch.as_tensor(Z, dtype=torch.float32, device=dev)
        dt = torch.zeros(len(x0), 2, device=dev, requires_grad=True)  # x, y offset (m)
        dyaw = torch.zeros(len(x0), device=dev, requires_grad=True)
        opt = torch.optim.Adam([dt, dyaw], lr=lr)
        # Gradients only w.r.t. the offsets (autograd.grad): the shared field's parameters
        # are never written, so concurrent queries on one map are safe.
        for _ in range(steps):
            t = torch.cat([t0[:, :2] + dt, t0[:, 2:]], 1)
            q = _qmul(_yaw_quat(dyaw), q0)
            mu, _ = self.field(torch.cat([t, q], 1))
            sim = (mu * zt).sum(1)
            dist = torch.sqrt((dt ** 2).sum(1) + 1e-12)
            loss = (-(sim) + lam * dist).sum()
            g_dt, g_yaw = torch.autograd.grad(loss, [dt, dyaw])
            dt.grad, dyaw.grad = g_dt, g_yaw
            opt.step()
        with torch.no_grad():
            t = torch.cat([t0[:, :2] + dt, t0[:, 2:]], 1)
            q = _qmul(_yaw_quat(dyaw), q0)
        out = torch.cat([t, q], 1).double().cpu().numpy()
        out[:, 3:] = canonicalize_quat(out[:, 3:])
        return out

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
        K, H, d = self.heading_mu.shape
        HS = (self.heading_mu.reshape(K * H, d) @ Z).reshape(K, H, len(ok))  # [K, H, B]
        SS = (self.sup_mu.reshape(-1, d) @ Z).reshape(len(self.sup_mu), H, len(ok))  # [S, H, B]
        KS = self.kf_emb @ Z if len(self.kf_emb) else None  # [M, B]
        coarse = []
        for b, (i, z, start, cfg) in enumerate(ok):
            try:
                coarse.append((i, z, start, cfg, self._coarse(start, cfg, HS[:, :, b], SS[:, :, b], z,
                                                              None if KS is None else KS[:, b])))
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
                z: np.ndarray, ks: np.ndarray | None = None) -> dict:
        """The coarse stage of one query from its scores ``hs [K, H]`` (nodes), ``ss [S, H]`` (edge
        support points) and ``ks [M]`` (keyframes): goal node, base pose, route, top-k candidates,
        confidence. With a splat grid (and the goal ``z``), the goal pose is the best within the
        goal's splat region."""
        best_h = hs.argmax(1)
        sims = hs[np.arange(len(hs)), best_h]
        region = self.splat_region(z)
        pick_n, pick_s = (sims, ss) if region is None else \
            (np.where(region[0], sims, -np.inf), np.where(region[1][:, None], ss, -np.inf))
        goal_node = int(np.argmax(rank_key(pick_n)))
        base_pose = self.heading_poses[goal_node, best_h[goal_node]]
        base_score = float(sims[goal_node])
        base_kappa = float(self.heading_kappa[goal_node, best_h[goal_node]])
        off_node = False  # the goal pose is not a node's (a support point's or a keyframe's)
        if len(self.sup_pos):
            j, jh = np.unravel_index(int(np.argmax(pick_s)), ss.shape)
            if pick_s[j, jh] > (base_score if np.isfinite(pick_n[goal_node]) else -np.inf):
                goal_node, off_node = self._support_end(int(j)), True
                base_pose = self.sup_poses[j, jh]
                base_score, base_kappa = float(ss[j, jh]), float(self.sup_kappa[j, jh])
        if cfg.keyframes and ks is not None and len(ks):
            j = int(np.argmax(ks))
            if ks[j] > base_score + cfg.keyframe_margin:  # a pose the field smoothed away matches better
                a, K = int(self.kf_anchor[j]), len(self.node_pos)
                if a < K:
                    goal_node, base_kappa = a, float(self.heading_kappa[a, 0])
                else:
                    goal_node, base_kappa = self._support_end(a - K), float(self.sup_kappa[a - K, 0])
                base_pose, base_score, off_node = self.kf_poses[j], float(ks[j]), True
        cands = [Candidate(i, self.heading_poses[i, best_h[i]].copy(), float(sims[i]),
                           float(self.heading_kappa[i, best_h[i]])) for i in self.top_candidates(sims, cfg.top_k)]
        if off_node or cands[0].node != goal_node:
            cands = [Candidate(goal_node, base_pose.copy(), base_score, base_kappa)] + cands[: cfg.top_k - 1]
        return {"sims": sims, "goal_node": goal_node, "base_pose": base_pose,
                "base_score": base_score, "base_kappa": base_kappa, "cands": cands,
                "confidence": self.confidence(hs, ss, z)}

    def _support_end(self, j: int) -> int:
        """The end of support point ``j``'s edge nearer along the edge (the node it is reported by)."""
        e = int(self.sup_edge[j])
        u, v = (int(x) for x in self.graph.edges[e])
        return u if float(self.sup_arc[j]) <= float(self.graph.lengths[e]) - float(self.sup_arc[j]) else v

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
        fine_poses, fine_len = self._fine_path(g_pt.point, gpose, yaw0, yaw1, cfg.fine_path_points)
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

"""The topological graph of a level, built from a traversal.

Nodes store **poses only** (``T_world_camera``, ``[tx, ty, tz, qx, qy, qz, qw]``, scalar
last, canonical ``w >= 0``). Every edge carries the polyline of positions the robot
actually traversed between its two nodes, so a path along edges is a path the robot has
driven (or, for the short *revisit links*, a straight hop of at most
``GraphConfig.link_radius_m`` between two places it has been).

Design of :func:`build_graph`
-----------------------------
* A **step** (``trajectory_step``) groups the cameras of one robot pose. The *robot
  position* and *heading* of a step are those of its **first camera** (lowest capture
  row): this camera is the step's **hub** node. Using a camera rather than the mean of
  the rig keeps every polyline endpoint exactly on a node position.
* **Keyframes**: the first step, then a new keyframe whenever the robot has travelled
  ``keyframe_dist_m`` along the traversal or turned ``keyframe_yaw_rad`` since the last
  keyframe; the last step and both ends of every traversal break are keyframes too.
  **All** cameras of a keyframe step become nodes (the rig's orientation diversity is
  what graph sampling later chooses from).
* **Rig edges** (a star, not a clique): each non-hub camera of a keyframe step is linked
  to its hub, polyline ``[p_hub, p_camera]`` (length = rig offset, 0 for co-located
  cameras). A star keeps the edge count linear in the number of cameras.
* **Traversal edges**: hubs of consecutive keyframes of one unbroken traversal segment
  are linked with the robot positions of every step between them (endpoints included).
* **Breaks**: a step-to-step move longer than the break threshold (see
  ``GraphConfig.break_dist_m``) is not traversable: no edge follows it. The graph is
  still built; callers check :meth:`TopoGraph.is_connected` and may keep
  :meth:`TopoGraph.largest_component`.
* **Revisit links**: hubs closer than ``link_radius_m`` (scipy ``cKDTree``) are linked
  by a straight segment when they lie on different traversal segments, or when the
  traversal between them is at least ``link_min_detour_m`` longer than the straight
  link (so the robot standing still or turning in place makes no links). Each hub gets
  at most ``max_link_per_node`` links, shortest first.

  **Assumption**: any two traversed positions within ``link_radius_m`` of each other are
  joined by free space (no wall is thinner than the radius between them). Keep the radius
  small (about a robot width, e.g. 1 m); revisit links are the only edges not driven.
  Crossings of two passes are linked only where keyframes of both passes fall within the
  radius; elsewhere the traversal itself still connects them (longer, never wrong).
"""

from __future__ import annotations

import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import networkx as nx
import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .config import require, require_int
from .errors import BundleError, LampError
from .fsio import atomic_write_bytes
from .graph_parts import FileScores, FlatPolylines
from .geometry import canonicalize_quat, wrap_angle, yaw_from_camera_quat

GRAPH_FORMAT = "lamp-graph/1"
ENDPOINT_TOL_M = 1e-5
"""Largest distance (m) allowed between a polyline end and its node's position."""
LENGTH_RTOL = 1e-6
"""Relative tolerance between an edge length and its polyline's length."""
QUAT_NORM_TOL = 1e-3


class GraphError(LampError, ValueError):
    """An inconsistent topological graph (bad index, shape, polyline or length)."""

    code = "BAD_GRAPH"


# --------------------------------------------------------------------------- config
@dataclass(frozen=True)
class GraphConfig:
    """How :func:`build_graph` turns a traversal into a topological graph."""

    keyframe_dist_m: float = 2.0
    """A new keyframe after this many metres travelled along the traversal."""
    keyframe_yaw_rad: float = 0.5
    """... or after the robot heading changed this much (rad) since the last keyframe."""
    link_radius_m: float = 1.0
    """Hubs of non-consecutive keyframes closer than this (m) get a straight revisit link.
    Assumes no wall separates traversed positions this close; 0 disables revisit links."""
    link_min_detour_m: float = 2.0
    """Two hubs of one traversal segment are linked only if driving between them is at
    least this much (m) longer than the straight link."""
    max_link_per_node: int = 4
    """At most this many revisit links per hub (the shortest are kept)."""
    break_factor: float = 10.0
    """A step-to-step move longer than ``break_factor`` x the median move (and longer than
    ``keyframe_dist_m``) is a break in the traversal (not linked). Ignored when
    ``break_dist_m`` is set."""
    break_dist_m: float | None = None
    """Explicit break threshold (m); ``None`` derives it from ``break_factor``."""

    def __post_init__(self) -> None:
        c = type(self).__name__
        for f in ("keyframe_dist_m", "keyframe_yaw_rad", "break_factor"):
            v = getattr(self, f)
            require(_is_num(v) and v > 0, c, f, v, "must be a finite number > 0")
        for f in ("link_radius_m", "link_min_detour_m"):
            v = getattr(self, f)
            require(_is_num(v) and v >= 0, c, f, v, "must be a finite number >= 0")
        require_int(self, "max_link_per_node", lo=0)
        v = self.break_dist_m
        require(v is None or (_is_num(v) and v > 0), c, "break_dist_m", v,
                "must be None or a finite number > 0")

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


# --------------------------------------------------------------------------- graph
@dataclass
class TopoGraph:
    """A topological graph whose nodes are camera poses and whose edges are traversed paths.

    ``poses [N, 7]`` T_world_camera (xyzw, canonical); ``source_index [N]`` capture row of
    each node; ``edges [E, 2]`` int with ``u < v``, no duplicates; ``lengths [E]`` metres
    (the polyline lengths); ``polylines`` E arrays ``[k >= 2, 3]`` ordered from ``u`` to
    ``v``, endpoints on the node positions; ``scores`` name -> ``[N]`` (sampling score
    terms, empty for a fresh graph); ``step [N]`` the trajectory step of each node's
    capture row (nodes sharing a step were one robot pose), or ``None`` when unknown.
    Construction validates everything and raises :class:`GraphError`.
    """

    poses: np.ndarray
    source_index: np.ndarray
    edges: np.ndarray
    lengths: np.ndarray
    polylines: Sequence[np.ndarray]
    scores: Mapping[str, np.ndarray] = field(default_factory=dict)
    step: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.poses = np.array(self.poses, dtype=np.float64, copy=True).reshape(-1, 7) \
            if np.size(self.poses) else np.zeros((0, 7))
        n = len(self.poses)
        if n == 0:
            raise GraphError("a graph needs at least one node")
        if not np.all(np.isfinite(self.poses)):
            bad = int(np.flatnonzero(~np.isfinite(self.poses).all(1))[0])
            raise GraphError(f"node {bad} has a non-finite pose {self.poses[bad].tolist()}")
        qn = np.linalg.norm(self.poses[:, 3:], axis=1)
        if np.any(np.abs(qn - 1.0) > QUAT_NORM_TOL):
            bad = int(np.flatnonzero(np.abs(qn - 1.0) > QUAT_NORM_TOL)[0])
            raise GraphError(f"node {bad} quaternion has norm {qn[bad]:.6g}, expected 1")
        self.poses[:, 3:] = _canonical_stable(self.poses[:, 3:], qn)

        self.source_index = _int_array(self.source_index, "source_index")
        if self.source_index.shape != (n,):
            raise GraphError(f"source_index has shape {self.source_index.shape}, expected ({n},)")
        if n and self.source_index.min() < 0:
            raise GraphError("source_index has negative entries")
        if self.step is not None:
            self.step = _int_array(self.step, "step")
            if self.step.shape != (n,):
                raise GraphError(f"step has shape {self.step.shape}, expected ({n},)")

        self.edges = _int_array(self.edges, "edges").reshape(-1, 2)
        e = len(self.edges)
        if e:
            if self.edges.min() < 0 or self.edges.max() >= n:
                bad = int(np.flatnonzero((self.edges < 0).any(1) | (self.edges >= n).any(1))[0])
                raise GraphError(f"edge {bad} = {self.edges[bad].tolist()} has a node index "
                                 f"outside [0, {n})")
            if np.any(self.edges[:, 0] >= self.edges[:, 1]):
                bad = int(np.flatnonzero(self.edges[:, 0] >= self.edges[:, 1])[0])
                raise GraphError(f"edge {bad} = {self.edges[bad].tolist()} must have u < v")
            key = self.edges[:, 0] * n + self.edges[:, 1]
            if len(np.unique(key)) != e:
                raise GraphError("edges contain duplicate (u, v) pairs")
        self.lengths = np.array(self.lengths, dtype=np.float64, copy=True).reshape(-1)
        if self.lengths.shape != (e,):
            raise GraphError(f"lengths has shape {self.lengths.shape}, expected ({e},)")
        if not np.all(np.isfinite(self.lengths)) or np.any(self.lengths < 0):
            raise GraphError("lengths must be finite and >= 0")

        if len(self.polylines) != e:
            raise GraphError(f"{len(self.polylines)} polylines for {e} edges")
        if isinstance(self.polylines, FlatPolylines):  # a loaded graph's: checked as the one array it is
            flat = self.polylines
            counts = np.diff(flat.offsets)
            if flat.points.ndim != 2 or flat.points.shape[1] != 3 or np.any(counts < 2):
                i = int(np.flatnonzero(counts < 2)[0]) if np.any(counts < 2) else 0
                raise GraphError(f"polyline of edge {i} has shape {(int(counts[i]), *flat.points.shape[1:])}, "
                                 f"expected [k >= 2, 3]")
        else:
            polys = []
            for i, p in enumerate(self.polylines):
                p = np.asarray(p, dtype=np.float64)
                if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2:
                    raise GraphError(f"polyline of edge {i} has shape {p.shape}, expected [k >= 2, 3]")
                polys.append(p)
            self.polylines = polys
        if e:
            pts, off = self.flat_polylines()
            if not np.all(np.isfinite(pts)):
                raise GraphError("polylines contain non-finite points")
            pos = self.poses[:, :3]
            d0 = np.linalg.norm(pts[off[:-1]] - pos[self.edges[:, 0]], axis=1)
            d1 = np.linalg.norm(pts[off[1:] - 1] - pos[self.edges[:, 1]], axis=1)
            bad = np.flatnonzero((d0 > ENDPOINT_TOL_M) | (d1 > ENDPOINT_TOL_M))
            if len(bad):
                b = int(bad[0])
                raise GraphError(f"polyline of edge {b} {self.edges[b].tolist()} does not start and "
                                 f"end at its nodes (off by {d0[b]:.3g} m and {d1[b]:.3g} m)")
            plen = _flat_lengths(pts, off)
            bad = np.flatnonzero(np.abs(plen - self.lengths) > LENGTH_RTOL * np.maximum(plen, 1.0))
            if len(bad):
                b = int(bad[0])
                raise GraphError(f"edge {b} has length {self.lengths[b]:.6g} m but its polyline is "
                                 f"{plen[b]:.6g} m long")

        scores = {}
        for k, v in dict(self.scores).items():
            v = np.array(v, dtype=np.float64, copy=True).reshape(-1)
            if not isinstance(k, str) or not k:
                raise GraphError(f"score name {k!r} must be a non-empty string")
            if v.shape != (n,):
                raise GraphError(f"score '{k}' has shape {v.shape}, expected ({n},)")
            if not np.all(np.isfinite(v)):
                raise GraphError(f"score '{k}' has non-finite values")
            scores[k] = v
        self.scores = scores

    # ------------------------------------------------------------------ basics
    @property
    def num_nodes(self) -> int:
        return int(len(self.poses))

    @property
    def num_edges(self) -> int:
        return int(len(self.edges))

    @property
    def positions(self) -> np.ndarray:
        """Node positions ``[N, 3]`` (a view)."""
        return self.poses[:, :3]

    def degree(self) -> np.ndarray:
        """Degree of each node ``[N]``."""
        return np.bincount(self.edges.reshape(-1), minlength=self.num_nodes).astype(np.int64)

    def flat_polylines(self) -> tuple[np.ndarray, np.ndarray]:
        """All polylines stacked: ``points [P, 3]`` and ``offsets [E + 1]`` (edge ``i`` is
        ``points[offsets[i]:offsets[i + 1]]``; a loaded graph's own arrays, not copies)."""
        if isinstance(self.polylines, FlatPolylines):
            return self.polylines.points, self.polylines.offsets
        counts = np.fromiter((len(p) for p in self.polylines), dtype=np.int64, count=len(self.polylines))
        off = np.zeros(len(counts) + 1, dtype=np.int64)
        np.cumsum(counts, out=off[1:])
        pts = np.concatenate(self.polylines, 0) if self.polylines else np.zeros((0, 3))
        return pts, off

    def polyline(self, e: int, from_node: int) -> np.ndarray:
        """Polyline ``[k, 3]`` of edge ``e`` oriented to start at ``from_node`` (a copy)."""
        if not 0 <= int(e) < self.num_edges:
            raise GraphError(f"edge index {e} outside [0, {self.num_edges})")
        u, v = (int(x) for x in self.edges[e])
        if from_node == u:
            return self.polylines[e].copy()
        if from_node == v:
            return self.polylines[e][::-1].copy()
        raise GraphError(f"node {from_node} is not an end of edge {e} ({u}, {v})")

    def edge_lookup(self) -> dict[int, int]:
        """Map ``u * N + v`` (``u < v``) -> edge index."""
        key = (self.edges[:, 0] * self.num_nodes + self.edges[:, 1]).tolist()
        return dict(zip(key, range(len(key))))

    def adjacency(self, weighted: bool = True, eps: float = 0.0) -> csr_matrix:
        """Symmetric sparse adjacency ``[N, N]``: entries ``length + eps`` (or 1)."""
        n = self.num_nodes
        w = (self.lengths + eps) if weighted else np.ones(self.num_edges)
        u, v = self.edges[:, 0], self.edges[:, 1]
        return coo_matrix((np.concatenate([w, w]), (np.concatenate([u, v]), np.concatenate([v, u]))),
                          shape=(n, n)).tocsr()

    def to_networkx(self) -> nx.Graph:
        """``nx.Graph`` with nodes ``0..N-1`` (attr ``pos`` = xyz tuple, ``source_index``) and
        edges with attrs ``length`` (m) and ``index`` (row in :attr:`edges`)."""
        g = nx.Graph()
        pos = self.positions.tolist()
        src = self.source_index.tolist()
        g.add_nodes_from((i, {"pos": tuple(pos[i]), "source_index": src[i]}) for i in range(self.num_nodes))
        g.add_edges_from((int(u), int(v), {"length": float(l), "index": i})
                         for i, ((u, v), l) in enumerate(zip(self.edges.tolist(), self.lengths.tolist())))
        return g

    def components(self) -> tuple[int, np.ndarray]:
        """``(count, label [N])`` of the connected components."""
        return connected_components(self.adjacency(weighted=False), directed=False)

    def is_connected(self) -> bool:
        return self.components()[0] == 1

    def subgraph(self, nodes: np.ndarray) -> "TopoGraph":
        """Induced subgraph on ``nodes`` (renumbered in ascending original order)."""
        n = self.num_nodes
        nodes = np.unique(_int_array(nodes, "nodes"))
        if len(nodes) == 0 or nodes[0] < 0 or nodes[-1] >= n:
            raise GraphError(f"subgraph nodes must be a non-empty subset of [0, {n})")
        new = np.full(n, -1, dtype=np.int64)
        new[nodes] = np.arange(len(nodes))
        keep = np.flatnonzero((new[self.edges[:, 0]] >= 0) & (new[self.edges[:, 1]] >= 0))
        return TopoGraph(
            poses=self.poses[nodes], source_index=self.source_index[nodes],
            edges=new[self.edges[keep]], lengths=self.lengths[keep],
            polylines=[self.polylines[i] for i in keep.tolist()],
            scores={k: v[nodes] for k, v in self.scores.items()},
            step=None if self.step is None else self.step[nodes])

    def largest_component(self) -> "TopoGraph":
        """The induced subgraph of the component with the most nodes (self if connected)."""
        count, label = self.components()
        if count == 1:
            return self
        big = int(np.argmax(np.bincount(label)))
        return self.subgraph(np.flatnonzero(label == big))

    def total_length(self) -> float:
        return float(self.lengths.sum())

    def nbytes(self) -> int:
        """Bytes of the arrays held (poses, indices, edges, lengths, polylines, scores)."""
        b = self.poses.nbytes + self.source_index.nbytes + self.edges.nbytes + self.lengths.nbytes
        b += sum(p.nbytes for p in self.polylines) + 8 * (self.num_edges + 1)
        b += sum(v.nbytes for v in self.scores.values())
        if self.step is not None:
            b += self.step.nbytes
        return int(b)

    def summary(self) -> dict[str, Any]:
        """JSON-able counts for bundle metadata."""
        count, _ = self.components()
        return {"nodes": self.num_nodes, "edges": self.num_edges, "components": int(count),
                "total_length_m": round(self.total_length(), 3), "nbytes": self.nbytes(),
                "polyline_points": int(sum(len(p) for p in self.polylines)),
                "scores": sorted(self.scores)}

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike) -> Path:
        """Write one ``.npz`` (no pickled objects), atomically. Returns the path."""
        path = Path(path)
        pts, off = self.flat_polylines()
        arrays: dict[str, np.ndarray] = {
            "format": np.array(GRAPH_FORMAT), "poses": self.poses, "source_index": self.source_index,
            "edges": self.edges, "lengths": self.lengths, "poly_points": pts, "poly_offsets": off,
            "score_names": np.array(sorted(self.scores), dtype=str).reshape(-1),
        }
        for k in sorted(self.scores):
            arrays[f"score__{k}"] = self.scores[k]
        if self.step is not None:
            arrays["step"] = self.step
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return atomic_write_bytes(path, buf.getvalue(), fsync=False)

    @classmethod
    def load(cls, path: str | os.PathLike, *, lazy_scores: bool = False) -> "TopoGraph":
        """Read a graph written by :meth:`save`; raises :class:`BundleError` naming the file.
        ``lazy_scores``: once validated, the score terms are not kept but read from the file when
        asked (:class:`FileScores`; a served level: 1 MB of a city level's RAM, read only at import)."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise BundleError(f"{path}: graph file not found") from None
        except Exception as e:  # noqa: BLE001 - corrupt zip, pickled object, ...
            raise BundleError(f"{path}: cannot read graph: {e}") from e
        fmt = str(data.get("format", ""))
        if fmt != GRAPH_FORMAT:
            raise BundleError(f"{path}: format is {fmt!r}, expected {GRAPH_FORMAT!r}")
        for k in ("poses", "source_index", "edges", "lengths", "poly_points", "poly_offsets", "score_names"):
            if k not in data:
                raise BundleError(f"{path}: missing array '{k}'")
        pts, off = data["poly_points"], data["poly_offsets"].astype(np.int64)
        ne = len(data["edges"])
        if off.shape != (ne + 1,) or (ne and (off[0] != 0 or off[-1] != len(pts) or np.any(np.diff(off) < 0))):
            raise BundleError(f"{path}: poly_offsets do not match {ne} edges and {len(pts)} points")
        scores = {}
        for name in data["score_names"].tolist():
            if f"score__{name}" not in data:
                raise BundleError(f"{path}: missing array 'score__{name}'")
            scores[name] = data[f"score__{name}"]
        try:
            if pts.ndim != 2 or pts.shape[1:] != (3,):
                raise BundleError(f"{path}: poly_points has shape {pts.shape}, expected [P, 3]")
            # the file's one array (no copy when float64, as written), not E view objects
            g = cls(poses=data["poses"], source_index=data["source_index"], edges=data["edges"],
                    lengths=data["lengths"], polylines=FlatPolylines(np.ascontiguousarray(pts, dtype=np.float64), off),
                    scores=scores, step=data.get("step"))
        except GraphError as e:
            raise BundleError(f"{path}: {e}") from e
        if lazy_scores and g.scores:
            g.scores = FileScores(path, list(g.scores))
        return g


def _canonical_stable(q: np.ndarray, norm: np.ndarray) -> np.ndarray:
    """Canonical quaternions ``[N, 4]`` that leave already-canonical unit rows bit-identical
    (renormalise only rows off unit norm, flip signs exactly), so validation is idempotent."""
    q = q.copy()
    off = np.abs(norm - 1.0) > 1e-12
    q[off] /= norm[off, None]
    flip = np.sum(canonicalize_quat(q) * q, axis=1) < 0
    q[flip] = -q[flip]
    return q


def _int_array(a: Any, name: str) -> np.ndarray:
    arr = np.asarray(a)
    if arr.size == 0:
        return np.zeros(arr.shape, dtype=np.int64)
    if arr.dtype.kind in "iu":
        return arr.astype(np.int64)
    if arr.dtype.kind == "f" and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)):
        return arr.astype(np.int64)
    raise GraphError(f"{name} must hold integers, got dtype {arr.dtype}")


def _flat_lengths(pts: np.ndarray, off: np.ndarray) -> np.ndarray:
    """Length of each polyline of a flat ``(points, offsets)`` pair ``[E]``."""
    if len(pts) < 2:
        return np.zeros(len(off) - 1)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)  # [P-1]; segment j joins j, j+1
    cum = np.concatenate([[0.0], np.cumsum(seg)])  # [P]
    return cum[off[1:] - 1] - cum[off[:-1]]


# --------------------------------------------------------------------------- build
def build_graph(poses: np.ndarray, steps: np.ndarray | None, cfg: GraphConfig | None = None) -> TopoGraph:
    """Build the topological graph of a traversal (see the module docstring).

    ``poses [N, 7]`` T_world_camera (xyzw); ``steps [N]`` integer trajectory step of each
    row (``None``: each row is its own step, in row order). Rows need not be sorted.
    """
    cfg = cfg or GraphConfig()
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != 7 or len(poses) == 0:
        raise GraphError(f"poses must have shape [N >= 1, 7], got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        bad = int(np.flatnonzero(~np.isfinite(poses).all(1))[0])
        raise GraphError(f"pose row {bad} is not finite: {poses[bad].tolist()}")
    qn = np.linalg.norm(poses[:, 3:], axis=1)
    if np.any(qn < 1e-9):
        raise GraphError(f"pose row {int(np.flatnonzero(qn < 1e-9)[0])} has a zero quaternion")
    poses = poses.copy()
    poses[:, 3:] = canonicalize_quat(poses[:, 3:])
    n = len(poses)
    steps = np.arange(n, dtype=np.int64) if steps is None else _int_array(steps, "steps").reshape(-1)
    if steps.shape != (n,):
        raise GraphError(f"steps has shape {steps.shape}, expected ({n},)")

    order = np.argsort(steps, kind="stable")  # [N] rows by (step, row)
    ustep, first, counts = np.unique(steps[order], return_index=True, return_counts=True)
    s_count = len(ustep)
    hub_row = order[first]  # [S] first camera (lowest row) of each step
    robot = poses[hub_row, :3]  # [S, 3]
    yaw = yaw_from_camera_quat(poses[hub_row, 3:])  # [S]

    disp = np.linalg.norm(np.diff(robot, axis=0), axis=1)  # [S-1]
    if cfg.break_dist_m is not None:
        thr = cfg.break_dist_m
    else:
        moving = disp[disp > 1e-9]
        med = float(np.median(moving)) if len(moving) else 0.0
        thr = max(cfg.break_factor * med, cfg.keyframe_dist_m)
    brk = disp > thr  # [S-1] no traversal across step s -> s+1
    seg = np.concatenate([[0], np.cumsum(brk)])  # [S] traversal segment of each step
    arc = np.concatenate([[0.0], np.cumsum(np.where(brk, 0.0, disp))])  # [S] along-track metres

    # Keyframes: sequential rule (travel or turn since the last keyframe).
    is_kf = np.zeros(s_count, dtype=bool)
    disp_l, yaw_l, brk_l = disp.tolist(), yaw.tolist(), brk.tolist()
    acc, yaw_ref = 0.0, 0.0
    kd, ky = cfg.keyframe_dist_m, cfg.keyframe_yaw_rad
    for s in range(s_count):
        if s == 0 or brk_l[s - 1]:
            take = True
        else:
            acc += disp_l[s - 1]
            take = (acc >= kd or abs(float(wrap_angle(yaw_l[s] - yaw_ref))) >= ky
                    or s == s_count - 1 or brk_l[s])
        if take:
            is_kf[s] = True
            acc, yaw_ref = 0.0, yaw_l[s]
    kfs = np.flatnonzero(is_kf)  # [M] keyframe step indices
    m = len(kfs)

    # Nodes: all cameras of keyframe steps, hub first, by capture row.
    kcount = counts[kfs]  # [M]
    node_off = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(kcount, out=node_off[1:])
    hubs = node_off[:-1]  # [M] node id of each keyframe's hub
    within = np.arange(node_off[-1]) - np.repeat(hubs, kcount)
    node_rows = order[np.repeat(first[kfs], kcount) + within]  # [N_nodes]
    node_poses = poses[node_rows]
    node_pos = node_poses[:, :3]

    edges: list[np.ndarray] = []
    polys: list[np.ndarray] = []

    # Rig edges: hub -> each other camera of the step.
    others = np.flatnonzero(within > 0)
    if len(others):
        hub_of = np.repeat(hubs, kcount)[others]
        edges.append(np.stack([hub_of, others], 1))
        polys.extend(np.stack([node_pos[hub_of], node_pos[others]], 1))  # each [2, 3]

    # Traversal edges between consecutive keyframes of one segment.
    same = seg[kfs[1:]] == seg[kfs[:-1]]  # [M-1]
    tk = np.flatnonzero(same)
    if len(tk):
        edges.append(np.stack([hubs[tk], hubs[tk + 1]], 1))
        a_l, b_l = kfs[tk].tolist(), kfs[tk + 1].tolist()
        polys.extend(robot[a:b + 1].copy() for a, b in zip(a_l, b_l))

    # Revisit links between hubs.
    if cfg.link_radius_m > 0 and cfg.max_link_per_node > 0 and m > 1:
        hp = robot[kfs]  # [M, 3] == node_pos[hubs]
        pairs = cKDTree(hp).query_pairs(cfg.link_radius_m, output_type="ndarray")  # [Q, 2] i < j
        if len(pairs):
            i, j = pairs[:, 0], pairs[:, 1]
            d = np.linalg.norm(hp[i] - hp[j], axis=1)
            si, sj = kfs[i], kfs[j]
            same_seg = seg[si] == seg[sj]
            detour = np.abs(arc[sj] - arc[si]) - d
            ok = ~same_seg | (detour >= cfg.link_min_detour_m)
            ok &= ~(same_seg & (np.abs(j - i) == 1))  # already a traversal edge
            i, j, d = i[ok], j[ok], d[ok]
            srt = np.lexsort((j, i, d))
            cap = cfg.max_link_per_node
            deg = np.zeros(m, dtype=np.int64)
            chosen = []
            for a, b in zip(i[srt].tolist(), j[srt].tolist()):
                if deg[a] < cap and deg[b] < cap:
                    deg[a] += 1
                    deg[b] += 1
                    chosen.append((a, b))
            if chosen:
                ch = np.asarray(chosen, dtype=np.int64)
                edges.append(np.stack([hubs[ch[:, 0]], hubs[ch[:, 1]]], 1))
                polys.extend(np.stack([hp[ch[:, 0]], hp[ch[:, 1]]], 1))

    e = np.concatenate(edges, 0) if edges else np.zeros((0, 2), dtype=np.int64)
    polys = [np.asarray(p, dtype=np.float64) for p in polys]
    pts_off = np.zeros(len(polys) + 1, dtype=np.int64)
    if polys:
        np.cumsum([len(p) for p in polys], out=pts_off[1:])
        lengths = _flat_lengths(np.concatenate(polys, 0), pts_off)
    else:
        lengths = np.zeros(0)
    return TopoGraph(poses=node_poses, source_index=node_rows, edges=e, lengths=lengths,
                     polylines=polys, scores={}, step=steps[node_rows])

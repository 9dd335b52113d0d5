"""The driven graph as a set of points: where a position lies on it, and routes between
points anywhere on it (DESIGN.md §6).

A sparse graph has nodes tens of metres apart, but every edge carries the polyline the
robot drove between its ends, so any point of those polylines is a place the robot has
been and can be routed from or to. :class:`EdgeLocator` finds the point of the graph
(a node, or a point on a traversed edge) nearest a position; :func:`route_between` routes
from one such point to another over the graph, leaving and entering edges mid-way.

Only numpy and scipy; the planner holds one locator per level (built at load).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
from scipy.spatial import cKDTree

from .graph import FlatPolylines, GraphError

LOCATOR_SPACING_M = 1.0
"""Spacing (m) of the index points along the polylines: the nearest index point is within
half of it of the nearest polyline point, and the answer is then projected exactly."""


def _flat_points(polylines: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``(points [P, 3] float64, first row of each polyline in it)``: the one array the polylines
    are row slices of (a loaded graph's), else their concatenation."""
    if isinstance(polylines, FlatPolylines):
        return polylines.points, polylines.offsets[:-1].copy()
    rows = [p for p in polylines if len(p)]
    base = rows[0].base if rows else None
    if isinstance(base, np.ndarray) and base.dtype == np.float64 and base.size % 3 == 0 and base.flags.c_contiguous \
            and all(p.base is base and p.dtype == np.float64 and p.flags.c_contiguous for p in rows):
        b0 = base.__array_interface__["data"][0]
        offs = [p.__array_interface__["data"][0] - b0 for p in rows]
        if all(o % 24 == 0 for o in offs):  # whole rows of the base seen as [P, 3] (a view, no copy)
            return base.reshape(-1, 3), np.array(
                [(p.__array_interface__["data"][0] - b0) // 24 if len(p) else 0 for p in polylines], dtype=np.int64)
    arrs = [np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in polylines]
    sizes = np.array([len(a) for a in arrs], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]) if len(arrs) else np.zeros(0, dtype=np.int64)
    return (np.concatenate(arrs) if arrs else np.zeros((0, 3))), starts


@dataclass(frozen=True)
class GraphPoint:
    """A point of the driven graph: on edge ``edge`` at ``arc`` metres from its ``u`` end along
    its polyline (``edge`` is -1 for a graph without edges: then ``node`` is the point)."""

    edge: int
    arc: float
    point: np.ndarray  # [3]
    distance_m: float
    """Distance (m, floor plane) from the located position to ``point``."""
    node: int = -1
    """The node at ``point`` when it is one (an edge end within 1 mm), else -1."""


class EdgeLocator:
    """Nearest points of a graph's edge polylines (floor plane), exact up to float rounding.

    Index points every :data:`LOCATOR_SPACING_M` along every segment (vertices included)
    find the candidate segment; the position is then projected onto it and its neighbours.
    """

    def __init__(self, node_pos: np.ndarray, edges: np.ndarray, polylines: Sequence[np.ndarray],
                 spacing_m: float = LOCATOR_SPACING_M):
        node_pos = np.asarray(node_pos, dtype=np.float64)
        self.node_pos = node_pos if node_pos.ndim == 2 and node_pos.shape[1] == 3 else node_pos.reshape(-1, 3)  # a view: no copy
        self.edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        self.lengths = np.zeros(len(polylines))
        # Segments as indices into one array of all polyline points (the loaded graph's own, when its
        # polylines are row slices of one array), not copies of their ends: on a city level the copies
        # were 2.2 MB, as much as the polylines.
        self._pts, starts = _flat_points(polylines)
        idx = np.int32 if len(self._pts) < 2**31 else np.int64
        self.starts = np.asarray(starts, dtype=idx)
        """Row of each polyline's first point in :attr:`points` ``[E]``."""
        self.counts = np.fromiter((len(p) for p in polylines), idx, len(polylines))
        """Points of each polyline ``[E]``."""
        keys = self.edges[:, 0] * len(self.node_pos) + self.edges[:, 1]
        order = np.argsort(keys, kind="stable")
        self._edge_keys, self._edge_ids = keys[order], order.astype(idx)
        """Edge keys ``u·K + v`` (``u < v``) sorted, and the edge of each: a route's edges by one search
        (the graph's ``edge_lookup`` dict of a city level held ~3 MB of Python objects)."""
        seg_first, seg_edge, seg_arc = [], [], []
        for e, pl in enumerate(polylines):
            pl = np.asarray(pl, dtype=np.float64)
            if len(pl) < 2:
                continue
            d = np.linalg.norm(np.diff(pl, axis=0), axis=1)
            cum = np.concatenate([[0.0], np.cumsum(d)])
            self.lengths[e] = cum[-1]
            seg_first.append(starts[e] + np.arange(len(d)))
            seg_edge.append(np.full(len(d), e, dtype=np.int32))
            seg_arc.append(cum[:-1])
        if seg_first:
            self._seg = np.concatenate(seg_first).astype(np.int64)  # [G] first point of each segment
            self.seg_edge, self.seg_arc = np.concatenate(seg_edge), np.concatenate(seg_arc)  # [G]
        else:
            self._seg = np.zeros(0, dtype=np.int64)
            self.seg_edge, self.seg_arc = np.zeros(0, dtype=np.int32), np.zeros(0)
        seg_len = np.linalg.norm((self.seg_b - self.seg_a)[:, :2], axis=1)
        n = np.maximum(1, np.ceil(seg_len / spacing_m).astype(np.int64))  # index points per segment
        owner = np.repeat(np.arange(len(seg_len)), n)
        t = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
        pts = self.seg_a[owner, :2] + (self.seg_b - self.seg_a)[owner, :2] * t[:, None]
        self._owner = owner.astype(np.int32)
        self._tree = cKDTree(pts) if len(pts) else None
        # Only a graph without segments is located by its nodes (a city level's tree was 0.77 MB).
        self._node_tree = cKDTree(self.node_pos[:, :2]) if self._tree is None and len(self.node_pos) else None
        self.spacing_m = float(spacing_m)

    @property
    def points(self) -> np.ndarray:
        """Every polyline point ``[P, 3]`` in one array (the loaded graph's own, when it is one)."""
        return self._pts

    @property
    def seg_a(self) -> np.ndarray:
        """``[G, 3]`` the first point of every segment (computed)."""
        return self._pts[self._seg] if len(self._seg) else np.zeros((0, 3))

    @property
    def seg_b(self) -> np.ndarray:
        """``[G, 3]`` the last point of every segment (computed)."""
        return self._pts[self._seg + 1] if len(self._seg) else np.zeros((0, 3))

    def node_route(self, nodes) -> np.ndarray:
        """The driven points of a node route ``[P, 3]``: the first node's position, then each edge's
        polyline (oriented from the node it leaves) without its first point, gathered from
        :attr:`points` at once (a loop over a city route's ~300 edges cost ~7 ms)."""
        nv = np.asarray(nodes, dtype=np.int64).reshape(-1)
        head = self.node_pos[nv[0]][None]
        if len(nv) < 2:
            return head.copy()
        a, b = nv[:-1], nv[1:]
        e = self.edges_between(a, b)
        fwd = self.edges[e, 0] == a
        start, length = self.starts[e].astype(np.int64), self.counts[e].astype(np.int64)
        m = np.maximum(length - 1, 0)  # points each edge adds
        own = np.repeat(np.arange(len(e)), m)
        j = np.arange(int(m.sum())) - np.repeat(np.cumsum(m) - m, m)  # 0.. within each edge
        idx = np.where(fwd[own], start[own] + 1 + j, start[own] + length[own] - 2 - j)
        return np.concatenate([head, self._pts[idx]], 0)

    def edges_between(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The edge joining each pair ``a[i]``, ``b[i]`` of nodes ``[n]`` (one sorted-key search);
        GraphError naming the first pair that no edge joins."""
        a, b = np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64)
        key = np.minimum(a, b) * len(self.node_pos) + np.maximum(a, b)
        at = np.searchsorted(self._edge_keys, key, side="right") - 1  # the last of equal keys, as a dict kept
        bad = (at < 0) | (self._edge_keys[np.maximum(at, 0)] != key)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise GraphError(f"nodes {int(a[i])} and {int(b[i])} are not joined by an edge")
        return self._edge_ids[at]

    def locate(self, position) -> GraphPoint:
        """The point of the graph nearest ``position`` (``[>=2]``, floor plane)."""
        p = np.asarray(position, dtype=np.float64).reshape(-1)
        xy = p[:2]
        if self._tree is None:
            if self._node_tree is None:
                raise ValueError("the graph has no nodes")
            d, i = self._node_tree.query(xy)
            return GraphPoint(-1, 0.0, self.node_pos[int(i)].copy(), float(d), int(i))
        # Every point of a segment is within one spacing of one of its index points, so the segment
        # holding the nearest point has an index point within (nearest index distance + spacing).
        d0, _ = self._tree.query(xy)
        segs = np.unique(self._owner[self._tree.query_ball_point(xy, float(d0) + self.spacing_m)])
        a, b = self._pts[self._seg[segs]], self._pts[self._seg[segs] + 1]
        ab = (b - a)[:, :2]
        L2 = (ab * ab).sum(1)
        t = np.where(L2 > 1e-18, ((xy - a[:, :2]) * ab).sum(1) / np.maximum(L2, 1e-18), 0.0).clip(0.0, 1.0)
        q = a + (b - a) * t[:, None]
        d = np.linalg.norm(q[:, :2] - xy, axis=1)
        j = int(np.argmin(d))
        s = int(segs[j])
        e = int(self.seg_edge[s])
        arc = float(self.seg_arc[s] + t[j] * math.sqrt(float(((b[j] - a[j]) ** 2).sum())))
        arc = min(max(arc, 0.0), float(self.lengths[e]))
        node = -1
        u, v = (int(x) for x in self.edges[e])
        if arc <= 1e-3:
            node = u
        elif self.lengths[e] - arc <= 1e-3:
            node = v
        return GraphPoint(e, arc, q[j].copy(), float(d[j]), node)

    def piece(self, polyline: np.ndarray, edge: int, a0: float, a1: float) -> np.ndarray:
        """Points of edge ``edge``'s ``polyline`` (u to v) from arc ``a0`` to arc ``a1`` (either
        order; both ends interpolated, the vertices between them kept) ``[k >= 2, 3]``."""
        pl = np.asarray(polyline, dtype=np.float64)
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pl, axis=0), axis=1))])
        lo, hi = sorted((float(a0), float(a1)))

        def at(s: float) -> np.ndarray:
            return np.array([np.interp(s, cum, pl[:, k]) for k in range(3)])

        inner = pl[(cum > lo + 1e-9) & (cum < hi - 1e-9)]
        out = np.concatenate([at(lo)[None], inner, at(hi)[None]], 0)
        return out if a0 <= a1 else out[::-1].copy()


ShortestPaths = Callable[[int], "tuple[Any, np.ndarray]"]
"""``shortest_paths(node) -> (dist, pred [K])``: Dijkstra from one node (cached by the planner); ``dist[i]``
is the distance to node ``i`` (an array, or :class:`TreeDistances`)."""


@dataclass(frozen=True)
class Route:
    """A route over the driven graph from one :class:`GraphPoint` to another."""

    nodes: list[int]
    """Graph nodes passed, in order (empty when both points lie on one edge and the route stays on it)."""
    points: np.ndarray
    """``[P, 3]`` the driven polyline, from the first point to the second."""
    length_m: float


def nearer_end(edges: np.ndarray, lengths: np.ndarray, edge: int, arc: float) -> int:
    """The end of ``edge`` nearer, along the edge, to the point ``arc`` metres from its ``u`` end."""
    u, v = (int(x) for x in edges[edge])
    return u if float(arc) <= float(lengths[edge]) - float(arc) else v


def _route(nodes: list, pts: np.ndarray) -> Route:
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9]) if len(pts) > 1 else \
        np.ones(len(pts), dtype=bool)
    pts = pts[keep]
    length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()) if len(pts) > 1 else 0.0
    return Route(list(nodes), pts, length)


def edge_ends(locator: EdgeLocator, gp: GraphPoint) -> list[tuple[int, float]]:
    """``(node, metres along the edge from the point to it)`` for the ends a point can leave by."""
    if gp.node >= 0 or gp.edge < 0:
        return [(gp.node, 0.0)]
    u, v = (int(x) for x in locator.edges[gp.edge])
    return [(u, gp.arc), (v, float(locator.lengths[gp.edge]) - gp.arc)]


def to_end(locator: EdgeLocator, polylines: Sequence[np.ndarray], gp: GraphPoint, end: int) -> np.ndarray:
    """The driven points from graph point ``gp`` along its edge to the edge's end ``end`` (``[0, 3]`` when
    ``gp`` is a node)."""
    if gp.node >= 0 or gp.edge < 0:
        return np.zeros((0, 3))
    u = int(locator.edges[gp.edge][0])
    return locator.piece(polylines[gp.edge], gp.edge, gp.arc, 0.0 if end == u else float(locator.lengths[gp.edge]))


class TreeDistances:
    """Shortest distances from the root of a Dijkstra tree, computed when asked from its predecessors
    ``pred [K]``: the edge weights along the tree path added root outwards, the same float64
    additions Dijkstra made (``np.add.accumulate`` is sequential), so the same numbers, for 4 bytes
    a node kept instead of 12. ``weights(nodes)`` gives the weights of a path's edges."""

    def __init__(self, start: int, pred: np.ndarray, weights: Callable[[list[int]], np.ndarray]):
        self.start, self.pred, self._weights = int(start), pred, weights

    def path(self, node: int) -> list[int] | None:
        """Nodes from the root to ``node``, or None when it cannot be reached."""
        node = int(node)
        if node != self.start and self.pred[node] < 0:
            return None
        out, pred = [node], self.pred
        while out[-1] != self.start:
            out.append(int(pred[out[-1]]))
        return out[::-1]

    def __getitem__(self, node: int) -> float:
        p = self.path(node)
        if p is None:
            return math.inf
        return float(np.add.accumulate(self._weights(p))[-1]) if len(p) > 1 else 0.0


PointTree = Callable[["GraphPoint"], "tuple[np.ndarray, np.ndarray, int]"]
"""``point_tree(gp) -> (dist, pred, root)``: one Dijkstra from a point inside an edge (a root joined to
both ends by the metres along the edge); ``dist`` and ``pred`` cover the nodes and the root."""


def route_between(locator: EdgeLocator, polylines: Sequence[np.ndarray], shortest_paths: ShortestPaths,
                  node_polyline: Callable[[list[int]], np.ndarray], a: GraphPoint, b: GraphPoint,
                  path_nodes: Callable[[int, int], list[int]], point_tree: PointTree | None = None) -> Route | None:
    """The shortest route from ``a`` to ``b`` over the graph, or None when none exists.

    Leaves ``a``'s edge by the cheaper end and enters ``b``'s edge by the cheaper end (the
    candidates are each end's Dijkstra distances plus the metres along the edges); when both lie
    on one edge, staying on it is a candidate too. With ``point_tree``, a start inside an edge is
    one Dijkstra from the point itself (which end it leaves by is that search's), not one per end.
    """
    # The cheapest way first (costs only), then its points: building every cheaper-so-far route's
    # polyline cost a city query several milliseconds.
    best: tuple[float, int | None, int] | None = None  # (metres, leave by, enter by); -1, -1: stay on the edge
    if a.edge >= 0 and a.edge == b.edge and a.node < 0 and b.node < 0:
        best = (abs(b.arc - a.arc), -1, -1)
    tree = None
    if point_tree is not None and a.edge >= 0 and a.node < 0:
        tree = point_tree(a)
        leaves: list[tuple[int | None, float, Any]] = [(None, 0.0, tree[0])]  # the search's own end
    else:
        leaves = [(na, la, shortest_paths(na)[0]) for na, la in edge_ends(locator, a)]
    for na, la, dist in leaves:
        for nb, lb in edge_ends(locator, b):
            c = la + float(dist[nb]) + lb
            if not math.isfinite(c) or (best is not None and c >= best[0] - 1e-9):
                continue
            best = (c, na, nb)
    if best is None:
        return None
    if best[1] is not None and best[1] < 0:
        nodes: list = []
        pts = locator.piece(polylines[a.edge], a.edge, a.arc, b.arc)
    else:
        nb = best[2]
        if tree is not None:  # back from nb to the point's root
            _, pred, root = tree
            nodes = [nb]
            while int(pred[nodes[-1]]) != root:
                nodes.append(int(pred[nodes[-1]]))
            nodes.reverse()
        else:
            nodes = path_nodes(int(best[1]), nb)  # type: ignore[arg-type]
        pts = np.concatenate([to_end(locator, polylines, a, nodes[0]), node_polyline(nodes),
                              to_end(locator, polylines, b, nb)[::-1]], 0)
    return _route(nodes, pts)

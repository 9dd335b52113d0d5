"""Graph sampling: keep a few informative nodes of the full graph, stay connected.

LAMP's score of a node ``i`` (all three terms min-max normalised to [0, 1] over the graph):

* **View coverage** ``S_vc``: ``1 - mean_{j in N_h(i)} |q_i . q_j|`` (``|q_i.q_j| =
  cos(theta_ij / 2)`` for the rotation angle theta between the two cameras). ``N_h(i)``
  is the ``h``-hop neighbourhood (``SamplingConfig.hops``, default 2) counted between
  **robot poses**: nodes sharing a trajectory step (``TopoGraph.step``, the cameras of one
  rig pose) form one place, places are adjacent when any of their nodes are linked, and
  ``N_h(i)`` is every other node whose place is within ``h`` hops of ``i``'s place. Without
  steps each node is its own place. (Counting hops on the rig star directly would make a
  hub camera's neighbourhood larger than its siblings' and bias the score.) A node
  with no neighbour gets 1: nothing near it sees its direction.
* **Uncertainty score** ``S_u`` from the field's concentration: ``minmax(log kappa)``.
  Higher kappa -> higher score: we keep nodes where the field is confident, because the
  coarse stage ranks nodes by ``F(x_v)`` and a confident prediction is a reliable one
  (the DESIGN's "uncertainty score = kappa"). ``log`` because kappa spans orders of
  magnitude and a min-max of raw kappa would be decided by a few outliers; the ranking by
  ``S_u`` alone is the same.
* **Semantic sensitivity** ``S_ss = minmax(||dF/dx||)``: central differences of the mean
  direction ``mu`` over x, y, z with step ``sensitivity_eps_m`` (and, optionally, over
  heading), ``||dF/dx||^2 = sum_a ||mu(x + eps e_a) - mu(x - eps e_a)||^2 / (2 eps)^2``.
* ``total = (w1 S_vc + w2 S_u + w3 S_ss) / (w1 + w2 + w3)``: the paper's weighted sum
  divided by the weight sum, so it lies in [0, 1] too (same ranking).

Sampled graph: whatever nodes are kept, :func:`contract_graph` assigns every full-graph
node to its nearest kept node along the graph (multi-source Dijkstra, scipy
``dijkstra(min_only=True)``), and links two kept nodes ``A``, ``B`` when a full edge
``(a, b)`` joins their cells, with the polyline ``path(A -> a) + edge(a, b) +
path(b -> B)`` made of traversed polylines, keeping the shortest per pair. Cells are
connected (a node's predecessor lies in its cell), so the result is connected when the
full graph is; every polyline point is a point of the full graph's polylines.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix, identity
from scipy.sparse.csgraph import dijkstra
from scipy.spatial.transform import Rotation

from .config import require, require_int
from .errors import LampError
from .graph import GraphError, TopoGraph

METHODS = ("lamp", "random_node", "random_degree", "random_walk", "forest_fire")
SCORE_KEYS = ("view_coverage", "uncertainty", "sensitivity", "total")
_DIJKSTRA_EPS = 1e-9
"""Added to every edge weight so zero-length edges stay edges (and ties prefer fewer hops)."""


class PoseField(Protocol):
    def predict(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``poses [N, 7]`` -> ``(mu [N, d] float32 unit, kappa [N])``."""


@dataclass(frozen=True)
class SamplingConfig:
    """Which nodes of the full graph the map keeps."""

    method: str = "lamp"
    """``lamp`` (top-K LAMP score) or a baseline: ``random_node`` (uniform),
    ``random_degree`` (probability proportional to degree), ``random_walk`` (walk with
    restarts), ``forest_fire`` (Leskovec & Faloutsos 2006)."""
    n_nodes: int | None = None
    """Number of nodes to keep; ``None`` uses ``fraction``. Capped at the graph size."""
    fraction: float = 0.1
    """Fraction of the full graph's nodes to keep when ``n_nodes`` is None (at least 1)."""
    weights: tuple[float, float, float] = (1.0, 1.0, 0.5)
    """Weights of (view coverage, uncertainty, semantic sensitivity) in the total score."""
    hops: int = 2
    """Neighbourhood radius (in hops between robot poses) of the view-coverage score."""
    sensitivity_eps_m: float = 0.25
    """Central-difference step (m) of the semantic-sensitivity score."""
    sensitivity_yaw_rad: float = 0.0
    """Central-difference step (rad) in heading added to the sensitivity (its per-radian
    derivative counts as per metre); 0 leaves heading out."""
    predict_batch: int = 2048
    """Nodes per field call while scoring (each call evaluates 7 poses per node)."""
    seed: int = 0
    """Seed of the random baselines (``lamp`` is deterministic)."""
    forest_fire_p: float = 0.7
    """Forward burning probability: each burning node ignites Geometric(1 - p) - 1 new
    neighbours (mean p / (1 - p))."""
    random_walk_restart: float = 0.15
    """Probability of flying back to the walk's start node at each step."""
    random_walk_stall_steps: int = 200
    """Steps without a new node after which the walk restarts from a new random node."""

    def __post_init__(self) -> None:
        c = type(self).__name__
        require(self.method in METHODS, c, "method", self.method, f"must be one of {METHODS}")
        require_int(self, "n_nodes", optional=True)
        require(_num(self.fraction) and 0 < self.fraction <= 1, c, "fraction", self.fraction,
                "must be in (0, 1]")
        w = self.weights
        require(isinstance(w, tuple) and len(w) == 3 and all(_num(x) and x >= 0 for x in w)
                and sum(w) > 0, c, "weights", w, "must be a tuple of 3 finite numbers >= 0 with a "
                "positive sum")
        require_int(self, "hops", lo=0)
        require(_num(self.sensitivity_eps_m) and self.sensitivity_eps_m > 0, c, "sensitivity_eps_m",
                self.sensitivity_eps_m, "must be a finite number > 0")
        require(_num(self.sensitivity_yaw_rad) and 0 <= self.sensitivity_yaw_rad < math.pi, c,
                "sensitivity_yaw_rad", self.sensitivity_yaw_rad, "must be in [0, pi)")
        require_int(self, "predict_batch")
        require_int(self, "seed", lo=0)
        require(_num(self.forest_fire_p) and 0 <= self.forest_fire_p < 1, c, "forest_fire_p",
                self.forest_fire_p, "must be in [0, 1)")
        require(_num(self.random_walk_restart) and 0 <= self.random_walk_restart < 1, c,
                "random_walk_restart", self.random_walk_restart, "must be in [0, 1)")
        require_int(self, "random_walk_stall_steps")

    def target_count(self, n: int) -> int:
        """Nodes to keep out of ``n``."""
        k = self.n_nodes if self.n_nodes is not None else max(1, int(round(self.fraction * n)))
        return int(min(k, n))

    def to_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["weights"] = list(self.weights)
        return d


def _num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


# --------------------------------------------------------------------------- scores
def minmax(x: np.ndarray) -> np.ndarray:
    """Min-max normalise to [0, 1]; a constant array maps to zeros (it carries no ranking)."""
    x = np.asarray(x, dtype=np.float64)
    if len(x) == 0:
        return x.copy()
    lo, hi = float(x.min()), float(x.max())
    if not hi - lo > 1e-12 * max(1.0, abs(hi)):
        return np.zeros_like(x)
    return (x - lo) / (hi - lo)


def neighbourhood(graph: TopoGraph, hops: int) -> csr_matrix:
    """Boolean ``[N, N]`` sparse matrix: ``j`` is in the ``hops``-hop neighbourhood of ``i``
    counted between places (trajectory steps), ``j != i``."""
    n = graph.num_nodes
    if graph.step is not None:
        _, place = np.unique(graph.step, return_inverse=True)
    else:
        place = np.arange(n)
    place = place.astype(np.int64).reshape(-1)
    npl = int(place.max()) + 1
    pu, pv = place[graph.edges[:, 0]], place[graph.edges[:, 1]]
    keep = pu != pv
    pu, pv = pu[keep], pv[keep]
    adj = coo_matrix((np.ones(2 * len(pu), dtype=np.float32), (np.concatenate([pu, pv]),
                      np.concatenate([pv, pu]))), shape=(npl, npl)).tocsr()
    adj.data[:] = 1.0
    reach = identity(npl, dtype=np.float32, format="csr")
    step_m = (identity(npl, dtype=np.float32, format="csr") + adj).tocsr()
    for _ in range(hops):
        reach = (reach @ step_m).tocsr()
        reach.data[:] = 1.0
    member = csr_matrix((np.ones(n, dtype=np.float32), (np.arange(n), place)), shape=(n, npl))
    nb = (member @ reach @ member.T).tocsr()  # [N, N]
    nb.setdiag(0)
    nb.eliminate_zeros()
    nb.data[:] = 1.0
    return nb


def view_coverage(graph: TopoGraph, hops: int = 2) -> np.ndarray:
    """Raw view coverage ``[N]``: ``1 - mean_{j in N_h(i)} |q_i . q_j|`` (1 when isolated)."""
    nb = neighbourhood(graph, hops).tocoo()
    q = graph.poses[:, 3:]  # [N, 4]
    dots = np.abs(np.einsum("ij,ij->i", q[nb.row], q[nb.col]))  # [nnz]
    n = graph.num_nodes
    s = np.bincount(nb.row, weights=dots, minlength=n)
    c = np.bincount(nb.row, minlength=n)
    out = np.ones(n)
    has = c > 0
    out[has] = 1.0 - s[has] / c[has]
    return out


def _check_prediction(mu: Any, kappa: Any, m: int) -> tuple[np.ndarray, np.ndarray]:
    mu = np.asarray(mu, dtype=np.float64)
    kappa = np.asarray(kappa, dtype=np.float64).reshape(-1)
    if mu.ndim != 2 or len(mu) != m or kappa.shape != (m,):
        raise LampError(f"field.predict returned mu {mu.shape} and kappa {kappa.shape} for {m} poses; "
                        f"expected [{m}, d] and [{m}]", code="BAD_FIELD")
    if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(kappa))):
        raise LampError("field.predict returned non-finite values", code="BAD_FIELD")
    return mu, kappa


def raw_field_terms(poses: np.ndarray, field: PoseField, cfg: SamplingConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(kappa [N], ||dF/dx|| [N])`` at ``poses [N, 7]``, batched through ``field.predict``."""
    poses = np.asarray(poses, dtype=np.float64)
    n = len(poses)
    eps = cfg.sensitivity_eps_m
    offs = [np.zeros(3)]
    for a in range(3):
        for sgn in (1.0, -1.0):
            o = np.zeros(3)
            o[a] = sgn * eps
            offs.append(o)
    use_yaw = cfg.sensitivity_yaw_rad > 0
    n_var = len(offs) + (2 if use_yaw else 0)
    if use_yaw:
        d = cfg.sensitivity_yaw_rad
        rz = [Rotation.from_euler("z", d), Rotation.from_euler("z", -d)]
    kappa = np.empty(n)
    grad = np.empty(n)
    for lo in range(0, n, cfg.predict_batch):
        p = poses[lo:lo + cfg.predict_batch]  # [B, 7]
        b = len(p)
        batch = []
        for o in offs:
            q = p.copy()
            q[:, :3] += o
            batch.append(q)
        if use_yaw:
            rot = Rotation.from_quat(p[:, 3:])
            for r in rz:
                q = p.copy()
                q[:, 3:] = (r * rot).as_quat()  # world-z rotation applied on the left
                batch.append(q)
        mu, kap = _check_prediction(*field.predict(np.concatenate(batch, 0)), n_var * b)
        mu = mu.reshape(n_var, b, -1)  # [V, B, d]
        kappa[lo:lo + b] = kap[:b]
        g2 = np.zeros(b)
        for a in range(3):
            g2 += np.sum((mu[1 + 2 * a] - mu[2 + 2 * a]) ** 2, axis=1) / (2 * eps) ** 2
        if use_yaw:
            g2 += np.sum((mu[7] - mu[8]) ** 2, axis=1) / (2 * cfg.sensitivity_yaw_rad) ** 2
        grad[lo:lo + b] = np.sqrt(g2)
    return kappa, grad


def compute_scores(graph: TopoGraph, field: PoseField, cfg: SamplingConfig | None = None) -> dict[str, np.ndarray]:
    """LAMP node scores ``{view_coverage, uncertainty, sensitivity, total}``, each ``[N]`` in
    [0, 1] (see the module docstring for the formulas)."""
    cfg = cfg or SamplingConfig()
    vc = minmax(view_coverage(graph, cfg.hops))
    kappa, grad = raw_field_terms(graph.poses, field, cfg)
    if np.any(kappa < 0):
        raise LampError("field.predict returned a negative kappa", code="BAD_FIELD")
    su = minmax(np.log(np.maximum(kappa, 1e-12)))
    ss = minmax(grad)
    w1, w2, w3 = cfg.weights
    total = (w1 * vc + w2 * su + w3 * ss) / (w1 + w2 + w3)
    return {"view_coverage": vc, "uncertainty": su, "sensitivity": ss, "total": total}


# --------------------------------------------------------------------------- selection
def select_nodes(graph: TopoGraph, cfg: SamplingConfig, scores: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """Indices (sorted, unique) of the nodes ``cfg.method`` keeps. ``lamp`` needs
    ``scores['total']``."""
    n = graph.num_nodes
    k = cfg.target_count(n)
    rng = np.random.default_rng(cfg.seed)
    if cfg.method == "lamp":
        if scores is None or "total" not in scores:
            raise LampError("method 'lamp' needs scores['total'] (see compute_scores)", code="BAD_CONFIG")
        total = np.asarray(scores["total"], dtype=np.float64)
        if total.shape != (n,):
            raise GraphError(f"scores['total'] has shape {total.shape}, expected ({n},)")
        keep = np.argsort(-total, kind="stable")[:k]
    elif cfg.method == "random_node":
        keep = rng.choice(n, size=k, replace=False)
    elif cfg.method == "random_degree":
        w = graph.degree().astype(np.float64) + 1e-9  # isolated nodes only when nothing else is left
        keep = rng.choice(n, size=k, replace=False, p=w / w.sum())
    elif cfg.method == "random_walk":
        keep = _random_walk(graph, k, cfg, rng)
    else:
        keep = _forest_fire(graph, k, cfg, rng)
    keep = np.unique(np.asarray(keep, dtype=np.int64))
    assert len(keep) == k, (len(keep), k)
    return keep


def _csr(graph: TopoGraph) -> tuple[np.ndarray, np.ndarray]:
    a = graph.adjacency(weighted=False)
    a.sort_indices()
    return a.indptr.astype(np.int64), a.indices.astype(np.int64)


def _random_walk(graph: TopoGraph, k: int, cfg: SamplingConfig, rng: np.random.Generator) -> np.ndarray:
    """Random walk with restarts (fly back to the start with prob c); a walk that finds no new
    node for ``random_walk_stall_steps`` steps starts again at a random unvisited node."""
    n = graph.num_nodes
    indptr, indices = _csr(graph)
    deg = np.diff(indptr).tolist()
    indptr_l, indices_l = indptr.tolist(), indices.tolist()
    visited = np.zeros(n, dtype=bool)
    start = int(rng.integers(n))
    cur, count, stall = start, 1, 0
    visited[start] = True
    c = cfg.random_walk_restart
    buf: list[float] = []
    while count < k:
        if len(buf) < 2:
            buf = rng.random(8192).tolist()
        u1, u2 = buf.pop(), buf.pop()
        dcur = deg[cur]
        if u1 < c or dcur == 0:
            cur = start
        else:
            cur = indices_l[indptr_l[cur] + min(int(u2 * dcur), dcur - 1)]
        if not visited[cur]:
            visited[cur] = True
            count += 1
            stall = 0
        else:
            stall += 1
            if stall >= cfg.random_walk_stall_steps:
                free = np.flatnonzero(~visited)
                start = int(free[rng.integers(len(free))])
                cur, stall = start, 0
                visited[start] = True
                count += 1
    return np.flatnonzero(visited)


def _forest_fire(graph: TopoGraph, k: int, cfg: SamplingConfig, rng: np.random.Generator) -> np.ndarray:
    """Forest Fire sampling: burn from a random unburned seed; each burning node ignites
    ``Geometric(1 - p) - 1`` of its unburned neighbours; a new seed when the fire dies."""
    n = graph.num_nodes
    indptr, indices = _csr(graph)
    burned = np.zeros(n, dtype=bool)
    count = 0
    p = cfg.forest_fire_p
    while count < k:
        free = np.flatnonzero(~burned)
        seed = int(free[rng.integers(len(free))])
        burned[seed] = True
        count += 1
        queue = deque([seed])
        while queue and count < k:
            v = queue.popleft()
            x = int(rng.geometric(1.0 - p)) - 1 if p > 0 else 0
            if x <= 0:
                continue
            nbrs = indices[indptr[v]:indptr[v + 1]]
            nbrs = nbrs[~burned[nbrs]]
            if len(nbrs) == 0:
                continue
            pick = rng.choice(nbrs, size=min(x, len(nbrs), k - count), replace=False)
            burned[pick] = True
            count += len(pick)
            queue.extend(pick.tolist())
    return np.flatnonzero(burned)


# --------------------------------------------------------------------------- contraction
def contract_graph(graph: TopoGraph, keep: np.ndarray, scores: dict[str, np.ndarray] | None = None) -> TopoGraph:
    """The graph on the kept nodes (renumbered in ascending order) whose edges follow
    traversed polylines of ``graph`` (see the module docstring). ``scores`` (full-graph
    arrays ``[N]``) are sliced to the kept nodes."""
    n = graph.num_nodes
    keep = np.unique(np.asarray(keep, dtype=np.int64))
    if len(keep) == 0 or keep[0] < 0 or keep[-1] >= n:
        raise GraphError(f"kept nodes must be a non-empty subset of [0, {n})")
    k = len(keep)
    new_id = np.full(n, -1, dtype=np.int64)
    new_id[keep] = np.arange(k)
    sub_scores = {name: np.asarray(v, dtype=np.float64)[keep] for name, v in (scores or {}).items()}
    step = None if graph.step is None else graph.step[keep]

    if graph.num_edges == 0 or k == 1:
        return TopoGraph(poses=graph.poses[keep], source_index=graph.source_index[keep],
                         edges=np.zeros((0, 2), np.int64), lengths=np.zeros(0), polylines=[],
                         scores=sub_scores, step=step)

    adj = graph.adjacency(weighted=True, eps=_DIJKSTRA_EPS)
    dist, pred, src = dijkstra(adj, directed=True, indices=keep, return_predecessors=True, min_only=True)
    owner = np.where(src >= 0, src, -1).astype(np.int64)  # [N] nearest kept node, -1 unreachable
    eu, ev = graph.edges[:, 0], graph.edges[:, 1]
    oa, ob = owner[eu], owner[ev]
    cross = np.flatnonzero((oa >= 0) & (ob >= 0) & (oa != ob))
    if len(cross) == 0:
        return TopoGraph(poses=graph.poses[keep], source_index=graph.source_index[keep],
                         edges=np.zeros((0, 2), np.int64), lengths=np.zeros(0), polylines=[],
                         scores=sub_scores, step=step)
    na, nb = new_id[oa[cross]], new_id[ob[cross]]
    lo, hi = np.minimum(na, nb), np.maximum(na, nb)
    cand = dist[eu[cross]] + graph.lengths[cross] + dist[ev[cross]]
    key = lo * k + hi
    srt = np.lexsort((cross, cand, key))
    first = np.concatenate([[True], key[srt][1:] != key[srt][:-1]])
    best = srt[first]  # positions into cross, one per kept pair, sorted by key

    lookup = graph.edge_lookup()
    pred_l = pred.tolist()
    polys = graph.polylines
    edges_u = graph.edges[:, 0].tolist()

    def hop(x: int, y: int) -> np.ndarray:
        a, b = (x, y) if x < y else (y, x)
        e = lookup[a * n + b]
        return polys[e] if edges_u[e] == x else polys[e][::-1]

    def chain_to_owner(x: int) -> list[int]:
        out = [x]
        while pred_l[out[-1]] >= 0:
            out.append(pred_l[out[-1]])
        return out  # [x, ..., owner]

    new_edges = np.stack([lo[best], hi[best]], 1)
    new_polys: list[np.ndarray] = []
    for ci in best.tolist():
        e = int(cross[ci])
        a, b = int(eu[e]), int(ev[e])
        left = chain_to_owner(a)[::-1]  # [owner(a), ..., a]
        right = chain_to_owner(b)  # [b, ..., owner(b)]
        pieces = [hop(x, y) for x, y in zip(left[:-1], left[1:])]
        pieces.append(polys[e])
        pieces.extend(hop(x, y) for x, y in zip(right[:-1], right[1:]))
        pts = np.concatenate([pieces[0]] + [p[1:] for p in pieces[1:]], 0)  # owner(a) -> owner(b)
        moved = np.concatenate([[True], np.any(pts[1:] != pts[:-1], axis=1)])
        pts = pts[moved]
        if len(pts) == 1:
            pts = np.concatenate([pts, pts], 0)
        if new_id[left[0]] > new_id[right[-1]]:
            pts = pts[::-1]
        new_polys.append(np.ascontiguousarray(pts))
    lengths = np.array([float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) for p in new_polys])
    return TopoGraph(poses=graph.poses[keep], source_index=graph.source_index[keep], edges=new_edges,
                     lengths=lengths, polylines=new_polys, scores=sub_scores, step=step)


def sample_graph(graph: TopoGraph, field: PoseField | None, cfg: SamplingConfig | None = None, *,
                 scores: dict[str, np.ndarray] | None = None) -> TopoGraph:
    """Sample ``graph`` with ``cfg.method`` and contract it (connected if ``graph`` is).

    ``field.predict(poses [N, 7]) -> (mu [N, d], kappa [N])`` scores the nodes (needed for
    ``lamp``; for the baselines it is optional and, when given, the result carries the
    scores too). ``scores`` may pass precomputed :func:`compute_scores` output instead.
    """
    cfg = cfg or SamplingConfig()
    if scores is None and field is not None:
        scores = compute_scores(graph, field, cfg)
    if cfg.method == "lamp" and scores is None:
        raise LampError("method 'lamp' needs a field (or precomputed scores)", code="BAD_CONFIG")
    keep = select_nodes(graph, cfg, scores)
    return contract_graph(graph, keep, scores)

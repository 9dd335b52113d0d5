import numpy as np
import pytest

from lamp_core.baselines import ram_nbytes
from lamp_core.coarse_index import _distinct
from lamp_core.geometry import camera_quat_from_yaw
from lamp_core.graph import TopoGraph
from lamp_core.lampmap import LampMap
from lamp_core.planner import Planner, PlannerConfig

RIG4 = [0.0, np.pi / 2, np.pi, 3 * np.pi / 2]


def planner(field, graph, **cfg):
    return Planner(field, graph, config=PlannerConfig(**cfg), rig_offsets=RIG4)


def goals(n, dim, seed=0):
    z = np.random.default_rng(seed).normal(size=(n, dim)).astype(np.float32)
    return z / np.linalg.norm(z, axis=1, keepdims=True)


def start():
    return np.concatenate([[0.0, 0.0, 1.2], camera_quat_from_yaw(0.0)])


def test_sketch_answers_as_the_exact_form(toy_field, toy_graph):
    """A lossy sketch (8 of 32 dimensions) re-ranked by the field gives the exact form's goal, pose,
    κ and top-k candidates (nodes, scores, κ) on every goal of the fixture."""
    exact = planner(toy_field, toy_graph, coarse_sketch_dims=0)
    lean = planner(toy_field, toy_graph, coarse_sketch_dims=8)
    assert exact.index.mode == "exact" and lean.index.mode == "sketch"
    for z in goals(24, 32):
        a, b = exact.query(z, start()), lean.query(z, start())
        assert b.goal_node == a.goal_node
        np.testing.assert_allclose(b.goal_pose, a.goal_pose, atol=1e-9)
        assert b.goal_score == pytest.approx(a.goal_score, abs=1e-5)
        assert b.goal_kappa == pytest.approx(a.goal_kappa, rel=1e-4)
        assert [c.node for c in b.candidates] == [c.node for c in a.candidates]
        for ca, cb in zip(a.candidates, b.candidates):
            assert cb.score == pytest.approx(ca.score, abs=1e-5) and cb.kappa == pytest.approx(ca.kappa, rel=1e-4)
            np.testing.assert_allclose(cb.pose, ca.pose, atol=1e-9)


def test_sketch_error_stays_within_its_bound(toy_field, toy_graph):
    exact = planner(toy_field, toy_graph, coarse_sketch_dims=0)
    lean = planner(toy_field, toy_graph, coarse_sketch_dims=8)
    Z = goals(16, 32, seed=1).T
    truth = exact.index.mu @ Z
    approx, width = lean.index.approx(Z)
    err = np.abs(approx - truth)
    assert err.max() > 1e-3  # the sketch is lossy here, so the bound is tested, not trivially met
    assert np.all(err <= width + 1e-5)


def test_certified_goals_pick_the_exact_rows(toy_field, toy_graph):
    lean = planner(toy_field, toy_graph, coarse_sketch_dims=16)
    exact = planner(toy_field, toy_graph, coarse_sketch_dims=0)
    Z = goals(16, 32, seed=2).T
    sc = lean.coarse_scores(Z, [lean.config] * Z.shape[1])
    assert all(1 <= n <= lean.index.R for n in sc.reranked)
    ex = exact.coarse_scores(Z, [exact.config] * Z.shape[1])
    for b in range(Z.shape[1]):
        top = lean.top_candidates(sc.HS[:, :, b].max(1), 5)
        assert top == exact.top_candidates(ex.HS[:, :, b].max(1), 5)


def test_index_bytes(toy_field, toy_graph):
    exact = planner(toy_field, toy_graph, coarse_sketch_dims=0)
    lean = planner(toy_field, toy_graph, coarse_sketch_dims=8)
    ix = lean.index
    R, r, d = ix.R, 8, 32
    U = len(ix.codes)  # distinct sketch rows, shared by the rows whose bytes are the same
    # codes, fp16 scale + residual per distinct row, the uint16 row map, κ per coarse point, the basis
    assert ix.nbytes() == U * r + U * 2 * 2 + R * 2 + (ix.K + ix.S) * 4 + d * r * 4
    assert exact.index.nbytes() == R * d * 4 + R * 4
    assert not hasattr(lean, "heading_mu") and not hasattr(lean, "node_mu")  # nothing else holds the means


def _lampmap(field, graph, **cfg):
    meta = {"site": "s", "level": "L1", "encoder": "test", "embedding_dim": 32}
    return LampMap(meta, field, graph, planner_config=PlannerConfig(**cfg))


def test_resident_breakdown_counts_everything_once(toy_field, toy_graph):
    lm = _lampmap(toy_field, toy_graph, coarse_sketch_dims=8)
    before = lm.resident_breakdown()
    assert before["planner"] == 0 and before["coarse_index"] == 0
    _ = lm.planner
    rb = lm.resident_breakdown()
    assert rb["coarse_index"] == lm.planner.index.nbytes() and rb["coarse_index_shared"] == 0  # no cache dir
    assert rb["total"] == rb["planner"] + rb["heatmap_grids"] + rb["other"] == lm.resident_nbytes()
    reserve = lm.planner.route_cache_reserve  # the route cache is counted at its bound
    assert reserve > 0 and rb["total"] == ram_nbytes(lm) + reserve  # the same objects, each once
    assert rb["planner"] == ram_nbytes(lm.planner) + reserve
    ex = _lampmap(toy_field, toy_graph, coarse_sketch_dims=0)
    _ = ex.planner
    assert ex.resident_nbytes() - lm.resident_nbytes() == ex.planner.index.nbytes() - lm.planner.index.nbytes()


def test_distinct_sketch_rows_are_stored_once():
    """Rows with the same (codes, scale, resid) bytes share one stored row; every row gets its own
    values back through ``row_of``, in order of first appearance."""
    rng = np.random.default_rng(3)
    base_c = rng.integers(-127, 128, size=(5, 8)).astype(np.int8)
    base_s = rng.random(5).astype(np.float16)
    base_r = rng.random(5).astype(np.float16)
    pick = np.array([3, 0, 3, 1, 0, 4, 3, 2, 2])
    c, s, r = base_c[pick], base_s[pick], base_r[pick].copy()
    r[-1] = np.nextafter(r[-1], np.float16(1))  # one bit apart: a distinct row
    uc, us, ur, row_of = _distinct(c, s, r)
    assert len(uc) == 6 and row_of.dtype == np.uint16
    np.testing.assert_array_equal(uc[row_of], c)
    np.testing.assert_array_equal(us[row_of], s)
    np.testing.assert_array_equal(ur[row_of], r)
    assert row_of.tolist()[:4] == [0, 1, 0, 2]  # first appearance order


def rig_graph(n: int = 3, spacing: float = 2.0):
    """An n × n grid of robot poses, each with the four cameras of RIG4 (one node each, the same
    position), the first cameras of neighbouring poses joined, the others joined to their first."""
    xs, ys = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing)
    pos = np.repeat(np.stack([xs.ravel(), ys.ravel(), np.full(n * n, 1.2)], 1), 4, axis=0)
    yaws = np.tile(RIG4, n * n) + 0.3
    poses = np.concatenate([pos, camera_quat_from_yaw(yaws)], 1)
    edges, polys = [], []
    for i in range(n * n):
        r, c = divmod(i, n)
        for j in ([i + 1] if c + 1 < n else []) + ([i + n] if r + 1 < n else []):
            edges.append((4 * i, 4 * j))
        edges += [(4 * i, 4 * i + k) for k in (1, 2, 3)]
    for a, b in edges:
        polys.append(np.stack([pos[a], (pos[a] + pos[b]) / 2, pos[b]]))
    lengths = [float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) for p in polys]
    return TopoGraph(poses=poses, source_index=np.arange(len(poses)), edges=np.array(edges),
                     lengths=np.array(lengths), polylines=polys, step=np.repeat(np.arange(n * n), 4))


def test_shared_rows_give_the_same_scores_and_bounds(toy_field):
    """The cameras of one robot pose turned to the rig's headings are the same poses: far fewer distinct
    sketch rows than rows. Every row gets the numbers its own stored row would give
    (scale·codes·basisᵀz and its bound), and the answers are the exact form's."""
    graph = rig_graph()
    lean = planner(toy_field, graph, coarse_sketch_dims=8)
    exact = planner(toy_field, graph, coarse_sketch_dims=0)
    ix = lean.index
    node_rows = ix.K * ix.H
    assert len(ix.codes) <= node_rows // 4 + (ix.R - node_rows) + 4 and len(ix.row_of) == ix.R
    Z = goals(6, 32, seed=4).T
    approx, width = ix.approx(Z)
    W = ix.basis.T @ Z
    codes, scale, resid = (np.asarray(a)[ix.row_of].astype(np.float64) for a in (ix.codes, ix.scale, ix.resid))
    np.testing.assert_allclose(approx, scale[:, None] * (codes @ W), rtol=1e-5, atol=1e-6)
    zperp = np.sqrt(np.maximum(0.0, 1 - (W * W).sum(0)))
    np.testing.assert_allclose(width, resid[:, None] * zperp + 0.5 * scale[:, None] * np.abs(W).sum(0),
                               rtol=1e-5, atol=1e-6)
    assert np.all(np.abs(approx - exact.index.mu @ Z) <= width + 1e-5)
    for z in Z.T:
        a, b = exact.query(z, start()), lean.query(z, start())
        assert b.goal_node == a.goal_node
        np.testing.assert_allclose(b.goal_pose, a.goal_pose, atol=1e-9)

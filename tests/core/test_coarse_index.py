import numpy as np
import pytest

from lamp_core.baselines import ram_nbytes
from lamp_core.geometry import camera_quat_from_yaw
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
    assert ix.nbytes() == R * r + R * 2 * 2 + (ix.K + ix.S) * 4 + d * r * 4  # codes, fp16 scale + residual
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
    assert rb["total"] == ram_nbytes(lm)  # the same objects, each once
    assert rb["planner"] == ram_nbytes(lm.planner)
    ex = _lampmap(toy_field, toy_graph, coarse_sketch_dims=0)
    _ = ex.planner
    assert ex.resident_nbytes() - lm.resident_nbytes() == ex.planner.index.nbytes() - lm.planner.index.nbytes()

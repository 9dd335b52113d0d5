"""Tests of lamp_core.sampling: scores, node selection and the contracted graph."""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.sparse.csgraph import dijkstra

from lamp_core.errors import ConfigError, LampError
from lamp_core.geometry import camera_quat_from_yaw, polyline_length
from lamp_core.graph import GraphConfig, TopoGraph, build_graph
from traversals import rig_capture
from lamp_core.sampling import (METHODS, SamplingConfig, compute_scores, contract_graph, raw_field_terms,
                                sample_graph, select_nodes, view_coverage)

Y_EDGE = 5.0
STEEP = 3.0


class FakeField:
    """mu = normalise(cos th, sin th, 0.3, 0...) with th = 0.05 x + 1.5 tanh(STEEP (y - Y_EDGE)):
    changes fast near y = Y_EDGE. kappa = 20 exp(0.1 x)."""

    dim = 8

    def __init__(self):
        self.calls: list[int] = []

    @staticmethod
    def theta(x, y):
        return 0.05 * x + 1.5 * np.tanh(STEEP * (y - Y_EDGE))

    def predict(self, poses):
        poses = np.asarray(poses)
        self.calls.append(len(poses))
        x, y = poses[:, 0], poses[:, 1]
        th = self.theta(x, y)
        mu = np.zeros((len(poses), self.dim))
        mu[:, 0], mu[:, 1], mu[:, 2] = np.cos(th), np.sin(th), 0.3
        mu /= np.linalg.norm(mu, axis=1, keepdims=True)
        return mu.astype(np.float32), (20 * np.exp(0.1 * x)).astype(np.float32)

    @staticmethod
    def grad_norm(x, y):
        """Analytic ||d mu / d(x, y, z)||: ||grad th|| / |v|, |v| = sqrt(1.09)."""
        dth_dx = 0.05
        dth_dy = 1.5 * STEEP / np.cosh(STEEP * (y - Y_EDGE)) ** 2
        return np.hypot(dth_dx, dth_dy) / np.sqrt(1.09)


# --------------------------------------------------------------------------- traversals


def along(corners, step=0.25):
    pts = []
    for (x0, y0), (x1, y1) in zip(corners[:-1], corners[1:]):
        n = max(1, int(round(np.hypot(x1 - x0, y1 - y0) / step)))
        f = np.arange(n) / n
        pts.append(np.stack([x0 + f * (x1 - x0), y0 + f * (y1 - y0)], 1))
    pts.append(np.array([corners[-1]], float))
    xy = np.concatenate(pts)
    d = np.diff(xy, axis=0, append=xy[-1:] + (xy[-1:] - xy[-2:-1]))
    return np.concatenate([xy, np.zeros((len(xy), 1))], 1), np.arctan2(d[:, 1], d[:, 0])


def loop_graph(n_steps=252, laps=1.0):
    t = np.linspace(0, 2 * np.pi * laps, n_steps, endpoint=False)
    pos = np.stack([10 * np.cos(t), 10 * np.sin(t), np.zeros_like(t)], 1)
    return build_graph(*rig_capture(pos, t + np.pi / 2))


# The L corridor: east along y = 0 to x = 10, north to y = 10, and back 0.3 m further
# out. The inner building (the wall) fills x <= 9.5, y >= 0.5.
WALL = ((-5.0, 0.5), (9.5, 15.0))


def l_corridor_graph():
    pos, head = along([(0, 0), (10, 0), (10, 10), (10.3, 10), (10.3, -0.3), (0, -0.3)])
    return build_graph(*rig_capture(pos, head), GraphConfig(link_radius_m=1.0))


def figure_eight_graph():
    t = np.linspace(0, 4 * np.pi, 700, endpoint=False)
    x, y = 10 * np.sin(t), 10 * np.sin(t) * np.cos(t)
    head = np.arctan2(np.gradient(y), np.gradient(x))
    return build_graph(*rig_capture(np.stack([x, y, np.zeros_like(x)], 1), head))


GRAPHS = {"loop": loop_graph, "l_corridor": l_corridor_graph, "figure_eight": figure_eight_graph}
_CACHE: dict[str, TopoGraph] = {}


def graph(name: str) -> TopoGraph:
    if name not in _CACHE:
        _CACHE[name] = GRAPHS[name]()
    return _CACHE[name]


def segment_hits_box(p0, p1, box) -> bool:
    """Does the 2-D segment p0-p1 meet the axis-aligned box ((xmin, ymin), (xmax, ymax))?
    (Liang-Barsky clipping.)"""
    (xmin, ymin), (xmax, ymax) = box
    t0, t1 = 0.0, 1.0
    for a, lo, hi in ((0, xmin, xmax), (1, ymin, ymax)):
        d = p1[a] - p0[a]
        if abs(d) < 1e-12:
            if p0[a] < lo or p0[a] > hi:
                return False
            continue
        ta, tb = (lo - p0[a]) / d, (hi - p0[a]) / d
        t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
        if t0 > t1:
            return False
    return True


def check_follows_traversal(sg: TopoGraph, full: TopoGraph) -> None:
    """Every sampled edge: endpoints on its nodes, length = polyline length, each segment a
    segment of a full-graph polyline, and never shorter than the full-graph shortest path."""
    segs = set()
    for p in full.polylines:
        r = np.round(p, 6)
        for a, b in zip(map(tuple, r[:-1]), map(tuple, r[1:])):
            segs.add((a, b))
            segs.add((b, a))
    full_node = {int(s): i for i, s in enumerate(full.source_index)}
    idx = np.array([full_node[int(s)] for s in sg.source_index])
    np.testing.assert_array_equal(sg.poses, full.poses[idx])
    dist = dijkstra(full.adjacency(), directed=True, indices=idx)[:, idx]  # [K, K]
    for e, (u, v) in enumerate(sg.edges):
        p = sg.polylines[e]
        assert u < v
        np.testing.assert_allclose(p[0], sg.poses[u, :3], atol=1e-9)
        np.testing.assert_allclose(p[-1], sg.poses[v, :3], atol=1e-9)
        assert sg.lengths[e] == pytest.approx(polyline_length(p), rel=1e-9, abs=1e-9)
        r = np.round(p, 6)
        for a, b in zip(map(tuple, r[:-1]), map(tuple, r[1:])):
            if a != b:
                assert (a, b) in segs, f"edge {e} segment {a}->{b} is not a traversed segment"
        assert sg.lengths[e] >= dist[u, v] - 1e-6


# --------------------------------------------------------------------------- config
@pytest.mark.parametrize("kw, field", [
    ({"method": "pagerank"}, "method"), ({"n_nodes": 0}, "n_nodes"), ({"n_nodes": 2.5}, "n_nodes"),
    ({"fraction": 0.0}, "fraction"), ({"fraction": 1.5}, "fraction"), ({"weights": (1.0, 1.0)}, "weights"),
    ({"weights": (0.0, 0.0, 0.0)}, "weights"), ({"weights": (-1.0, 1.0, 1.0)}, "weights"),
    ({"hops": -1}, "hops"), ({"sensitivity_eps_m": 0.0}, "sensitivity_eps_m"),
    ({"forest_fire_p": 1.0}, "forest_fire_p"), ({"seed": -1}, "seed"),
    ({"random_walk_restart": 1.0}, "random_walk_restart"), ({"predict_batch": 0}, "predict_batch"),
])
def test_bad_config(kw, field):
    with pytest.raises(ConfigError) as ei:
        SamplingConfig(**kw)
    assert field in str(ei.value)


def test_target_count():
    assert SamplingConfig(fraction=0.1).target_count(252) == 25
    assert SamplingConfig(fraction=0.001).target_count(100) == 1
    assert SamplingConfig(n_nodes=500).target_count(100) == 100


# --------------------------------------------------------------------------- scores
def test_scores_are_normalised_and_total_is_weighted():
    g = graph("loop")
    cfg = SamplingConfig(weights=(1.0, 1.0, 0.5))
    s = compute_scores(g, FakeField(), cfg)
    assert set(s) == {"view_coverage", "uncertainty", "sensitivity", "total"}
    for k in ("view_coverage", "uncertainty", "sensitivity"):
        assert s[k].shape == (g.num_nodes,)
        assert s[k].min() == pytest.approx(0.0) and s[k].max() == pytest.approx(1.0)
    expect = (s["view_coverage"] + s["uncertainty"] + 0.5 * s["sensitivity"]) / 2.5
    np.testing.assert_allclose(s["total"], expect)
    assert 0 <= s["total"].min() and s["total"].max() <= 1


def test_uncertainty_score_increases_with_kappa():
    g = graph("loop")
    s = compute_scores(g, FakeField())
    order = np.argsort(g.poses[:, 0])  # kappa grows with x
    assert np.all(np.diff(s["uncertainty"][order]) >= -1e-12)
    kappa = 20 * np.exp(0.1 * g.poses[:, 0])
    log_k = np.log(kappa)
    np.testing.assert_allclose(s["uncertainty"], (log_k - log_k.min()) / np.ptp(log_k), atol=1e-5)


def test_sensitivity_matches_analytic_gradient_and_is_high_near_the_edge():
    g = graph("loop")
    f = FakeField()
    _, grad = raw_field_terms(g.poses, f, SamplingConfig(sensitivity_eps_m=1e-3))
    x, y = g.poses[:, 0], g.poses[:, 1]
    np.testing.assert_allclose(grad, FakeField.grad_norm(x, y), rtol=2e-3, atol=2e-4)
    s = compute_scores(g, f)["sensitivity"]
    near, far = np.abs(y - Y_EDGE) < 1.0, np.abs(y - Y_EDGE) > 4.0
    assert near.sum() > 4 and far.sum() > 4
    assert s[near].mean() > 5 * s[far].mean()
    assert np.argmax(s) in np.flatnonzero(near)


def test_batched_scores_equal_unbatched():
    g = graph("loop")
    f = FakeField()
    a = compute_scores(g, f, SamplingConfig(predict_batch=16))
    assert max(f.calls) <= 7 * 16 and len(f.calls) == -(-g.num_nodes // 16)
    b = compute_scores(g, FakeField(), SamplingConfig(predict_batch=100000))
    for k in a:
        np.testing.assert_allclose(a[k], b[k], atol=1e-9)


def test_yaw_sensitivity_adds_heading_derivative():
    class YawField(FakeField):
        def predict(self, poses):
            mu, kappa = super().predict(poses)
            from lamp_core.geometry import yaw_from_camera_quat
            yaw = yaw_from_camera_quat(np.asarray(poses)[:, 3:])
            mu = mu.astype(np.float64)
            mu[:, 3] = np.cos(yaw)
            mu[:, 4] = np.sin(yaw)
            return (mu / np.linalg.norm(mu, axis=1, keepdims=True)).astype(np.float32), kappa

    g = graph("loop")
    _, g0 = raw_field_terms(g.poses, YawField(), SamplingConfig(sensitivity_yaw_rad=0.0))
    _, g1 = raw_field_terms(g.poses, YawField(), SamplingConfig(sensitivity_yaw_rad=0.01))
    assert np.all(g1 > g0 + 0.1)


def test_view_coverage_unique_orientation_scores_highest():
    yaws = np.zeros(7)
    yaws[3] = np.pi  # looks back where nobody else looks
    poses = np.concatenate([np.stack([np.arange(7.0), np.zeros(7), np.zeros(7)], 1), camera_quat_from_yaw(yaws)], 1)
    polys = [np.array([[i, 0, 0], [i + 1, 0, 0]], float) for i in range(6)]
    g = TopoGraph(poses, np.arange(7), np.array([[i, i + 1] for i in range(6)]), np.ones(6), polys)
    vc = view_coverage(g, hops=2)
    assert int(np.argmax(vc)) == 3
    assert vc[3] == pytest.approx(1.0)  # |q.q'| = cos(pi/2) = 0 with every neighbour
    # only its 2-hop neighbours see node 3: node 0 does not
    assert vc[0] == pytest.approx(0.0)
    assert vc[1] == pytest.approx(1 - 2 / 3)


def test_view_coverage_is_symmetric_over_the_rig():
    """Hops count between robot poses: every camera of a symmetric rig scores the same."""
    g = graph("loop")
    vc = view_coverage(g)
    spread = [np.ptp(vc[g.step == s]) for s in np.unique(g.step)]
    assert max(spread) < 1e-9
    # counting hops on the rig star itself would favour non-hub cameras
    bare = TopoGraph(g.poses, g.source_index, g.edges, g.lengths, g.polylines)
    vb = view_coverage(bare)
    hub = np.r_[True, g.step[1:] != g.step[:-1]]
    assert vb[~hub].mean() > vb[hub].mean() + 0.05


def test_bad_field_output():
    class Broken:
        def predict(self, poses):
            return np.zeros((len(poses) - 1, 3), np.float32), np.ones(len(poses))

    class NaNField:
        def predict(self, poses):
            return np.full((len(poses), 3), np.nan, np.float32), np.ones(len(poses))

    g = graph("loop")
    with pytest.raises(LampError, match="predict") as ei:
        compute_scores(g, Broken())
    assert ei.value.code == "BAD_FIELD"
    with pytest.raises(LampError, match="non-finite"):
        compute_scores(g, NaNField())


# --------------------------------------------------------------------------- selection
def test_lamp_keeps_the_top_k_totals():
    g = graph("figure_eight")
    cfg = SamplingConfig(n_nodes=40)
    s = compute_scores(g, FakeField(), cfg)
    keep = select_nodes(g, cfg, s)
    assert len(keep) == 40 and len(np.unique(keep)) == 40
    rest = np.setdiff1d(np.arange(g.num_nodes), keep)
    assert s["total"][keep].min() >= s["total"][rest].max()
    sg = sample_graph(g, FakeField(), cfg)
    full_node = {int(v): i for i, v in enumerate(g.source_index)}
    np.testing.assert_array_equal(np.sort([full_node[int(v)] for v in sg.source_index]), keep)
    for k in s:
        np.testing.assert_allclose(sg.scores[k], s[k][keep])


def test_lamp_needs_a_field():
    with pytest.raises(LampError, match="field"):
        sample_graph(graph("loop"), None, SamplingConfig(method="lamp"))


def test_random_degree_prefers_high_degree():
    g = graph("loop")  # hubs have degree >= 5, other cameras 1
    hub = g.degree() >= 3
    frac = {m: np.mean([hub[select_nodes(g, SamplingConfig(method=m, n_nodes=25, seed=s))].mean()
                        for s in range(6)]) for m in ("random_node", "random_degree")}
    assert frac["random_degree"] > 0.45 > frac["random_node"]


@pytest.mark.parametrize("method", ["random_walk", "forest_fire"])
def test_exploration_samplers_pick_clustered_nodes(method):
    g = graph("l_corridor")

    def comps(m, seed):
        return g.subgraph(select_nodes(g, SamplingConfig(method=m, n_nodes=40, seed=seed))).components()[0]

    walk = np.mean([comps(method, s) for s in range(5)])
    uniform = np.mean([comps("random_node", s) for s in range(5)])
    assert walk < 0.5 * uniform


@pytest.mark.parametrize("method", METHODS)
def test_deterministic_given_seed(method):
    g = graph("loop")
    f = FakeField()
    a = sample_graph(g, f, SamplingConfig(method=method, n_nodes=20, seed=7))
    b = sample_graph(g, f, SamplingConfig(method=method, n_nodes=20, seed=7))
    np.testing.assert_array_equal(a.source_index, b.source_index)
    np.testing.assert_array_equal(a.edges, b.edges)
    np.testing.assert_array_equal(a.lengths, b.lengths)
    if method != "lamp":
        c = sample_graph(g, f, SamplingConfig(method=method, n_nodes=20, seed=8))
        assert not np.array_equal(a.source_index, c.source_index)


# --------------------------------------------------------------------------- contraction
@pytest.mark.parametrize("name", list(GRAPHS))
@pytest.mark.parametrize("method", METHODS)
def test_sampled_graph_is_connected_and_follows_traversal(name, method):
    g = graph(name)
    assert g.is_connected()
    sg = sample_graph(g, FakeField(), SamplingConfig(method=method, n_nodes=25, seed=1))
    assert sg.num_nodes == 25
    assert sg.is_connected()
    check_follows_traversal(sg, g)
    assert set(sg.scores) == {"view_coverage", "uncertainty", "sensitivity", "total"}
    np.testing.assert_array_equal(sg.step, g.step[np.isin(g.source_index, sg.source_index)])


@pytest.mark.parametrize("method", METHODS)
def test_no_sampled_edge_crosses_the_wall(method):
    g = graph("l_corridor")
    # the test can fail: a straight hop from the corridor's east leg to its north leg does
    assert segment_hits_box((5.0, 0.0), (10.0, 5.0), WALL)
    assert not segment_hits_box((5.0, 0.0), (10.0, 0.0), WALL)
    rank = np.searchsorted(np.unique(g.step), g.step)
    assert sum(abs(rank[u] - rank[v]) > 1 for u, v in g.edges) >= 5  # the two passes are linked
    for p in g.polylines:
        assert not any(segment_hits_box(a, b, WALL) for a, b in zip(p[:-1, :2], p[1:, :2]))
    for seed in range(3):
        sg = sample_graph(g, FakeField(), SamplingConfig(method=method, n_nodes=12, seed=seed))
        assert sg.is_connected()
        for e, p in enumerate(sg.polylines):
            for a, b in zip(p[:-1, :2], p[1:, :2]):
                assert not segment_hits_box(a, b, WALL), f"edge {e} crosses the wall at {a}->{b}"
        # sampled nodes on both legs exist, so the contraction had to route round the corner
        xy = sg.poses[:, :2]
        if (xy[:, 1] > 3).any() and (xy[:, 0] < 7).any():
            assert sg.lengths.max() > 3.0


def test_keep_everything_returns_the_full_graph():
    g = graph("loop")
    sg = sample_graph(g, None, SamplingConfig(method="random_node", n_nodes=10**6))
    assert sg.num_nodes == g.num_nodes and sg.scores == {}
    oa, ob = np.lexsort(sg.edges.T[::-1]), np.lexsort(g.edges.T[::-1])  # by (u, v)
    np.testing.assert_array_equal(sg.edges[oa], g.edges[ob])
    np.testing.assert_allclose(sg.lengths[oa], g.lengths[ob])


def test_single_node_and_disconnected_graphs():
    g = graph("loop")
    one = contract_graph(g, [5])
    assert one.num_nodes == 1 and one.num_edges == 0 and one.is_connected()
    a, ha = along([(0, 0), (20, 0)], 0.5)
    b, hb = along([(100, 0), (110, 0)], 0.5)
    broken = build_graph(*rig_capture(np.concatenate([a, b]), np.concatenate([ha, hb])))
    assert broken.components()[0] == 2
    sg = sample_graph(broken, FakeField(), SamplingConfig(n_nodes=10))
    check_follows_traversal(sg, broken)
    assert sg.components()[0] <= 2


def test_sampled_graph_save_load(tmp_path):
    g = graph("figure_eight")
    sg = sample_graph(g, FakeField(), SamplingConfig(n_nodes=30))
    h = TopoGraph.load(sg.save(tmp_path / "graph.npz"))
    np.testing.assert_array_equal(h.edges, sg.edges)
    np.testing.assert_array_equal(h.source_index, sg.source_index)
    for k in sg.scores:
        np.testing.assert_array_equal(h.scores[k], sg.scores[k])
    for p, q in zip(h.polylines, sg.polylines):
        np.testing.assert_array_equal(p, q)
    assert h.is_connected()


def test_campus_scale_timing():
    """60k camera poses (15k steps, 4 cameras, 0.5 m apart on a street grid), K = 2000."""
    rng = np.random.default_rng(0)
    cur, d, pos = np.zeros(2), np.array([1.0, 0.0]), []
    while len(pos) < 15000:
        for _ in range(80):
            cur = cur + 0.5 * d
            pos.append(cur.copy())
        c = rng.integers(3)
        d = np.array([-d[1], d[0]]) if c == 1 else np.array([d[1], -d[0]]) if c == 2 else d
        if np.abs(cur + 40 * d).max() > 300:
            d = -d
    pos = np.concatenate([np.array(pos[:15000]), np.ones((15000, 1))], 1)
    head = np.arctan2(np.gradient(pos[:, 1]), np.gradient(pos[:, 0]))
    poses, steps = rig_capture(pos, head, offset=0.0)
    assert len(poses) == 60000
    t0 = time.perf_counter()
    g = build_graph(poses, steps, GraphConfig(keyframe_dist_m=0.5))  # every step: 60k nodes
    t1 = time.perf_counter()
    sg = sample_graph(g, FakeField(), SamplingConfig(n_nodes=2000))
    t2 = time.perf_counter()
    assert g.num_nodes == 60000 and g.is_connected()
    assert sg.num_nodes == 2000 and sg.is_connected()
    print(f"build_graph {t1 - t0:.2f} s, sample_graph {t2 - t1:.2f} s "
          f"({g.num_nodes} -> {sg.num_nodes} nodes, {sg.num_edges} edges)")
    assert t2 - t0 < 30.0

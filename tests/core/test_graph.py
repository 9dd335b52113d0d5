"""Tests of lamp_core.graph on small synthetic traversals."""

from __future__ import annotations

import numpy as np
import pytest

from lamp_core.errors import BundleError, ConfigError
from lamp_core.geometry import camera_quat_from_yaw, polyline_length
from lamp_core.graph import FileScores, FlatPolylines, GraphConfig, GraphError, TopoGraph, build_graph
from traversals import RIG, RIG_OFFSET_M, rig_capture





def loop_traversal(n_steps: int = 252, radius: float = 10.0, laps: float = 1.0):
    t = np.linspace(0, 2 * np.pi * laps, n_steps, endpoint=False)
    pos = np.stack([radius * np.cos(t), radius * np.sin(t), np.ones_like(t)], 1)
    return rig_capture(pos, t + np.pi / 2)


def polyline_path(corners: list[tuple[float, float]], step: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``[S, 3]`` every ``step`` m along straight pieces through ``corners``, and headings."""
    pts = []
    for (x0, y0), (x1, y1) in zip(corners[:-1], corners[1:]):
        n = max(1, int(round(np.hypot(x1 - x0, y1 - y0) / step)))
        f = np.arange(n) / n
        pts.append(np.stack([x0 + f * (x1 - x0), y0 + f * (y1 - y0)], 1))
    pts.append(np.array([corners[-1]], dtype=float))
    xy = np.concatenate(pts, 0)
    d = np.diff(xy, axis=0, append=xy[-1:] + (xy[-1:] - xy[-2:-1]))
    head = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([xy, np.zeros((len(xy), 1))], 1), head


def check_consistent(g: TopoGraph) -> None:
    for e, (u, v) in enumerate(g.edges):
        assert u < v
        p = g.polylines[e]
        np.testing.assert_allclose(p[0], g.poses[u, :3], atol=1e-9)
        np.testing.assert_allclose(p[-1], g.poses[v, :3], atol=1e-9)
        assert g.lengths[e] == pytest.approx(polyline_length(p), rel=1e-9, abs=1e-9)


# --------------------------------------------------------------------------- config
@pytest.mark.parametrize("kw", [
    {"keyframe_dist_m": 0}, {"keyframe_dist_m": float("nan")}, {"keyframe_yaw_rad": -1},
    {"link_radius_m": -0.1}, {"max_link_per_node": -1}, {"max_link_per_node": 1.5},
    {"break_factor": 0}, {"break_dist_m": 0.0}, {"link_min_detour_m": float("inf")},
])
def test_bad_config(kw):
    with pytest.raises(ConfigError) as ei:
        GraphConfig(**kw)
    assert next(iter(kw)) in str(ei.value)


def test_config_is_frozen():
    cfg = GraphConfig()
    with pytest.raises(Exception):
        cfg.keyframe_dist_m = 3.0  # type: ignore[misc]


# --------------------------------------------------------------------------- build
def test_loop_nodes_keyframes_and_edges():
    poses, steps = loop_traversal()  # 252 steps * 0.249 m = 62.8 m
    cfg = GraphConfig(keyframe_dist_m=2.0, keyframe_yaw_rad=3.0)  # distance rule only
    g = build_graph(poses, steps, cfg)
    check_consistent(g)
    assert g.is_connected()
    assert g.num_nodes % RIG == 0
    kf_steps = np.unique(g.step)
    # every camera of a keyframe step is a node, nodes are grouped hub-first by row
    assert np.array_equal(np.sort(g.source_index), np.flatnonzero(np.isin(steps, kf_steps)))
    np.testing.assert_allclose(g.poses, poses[g.source_index], atol=1e-12)
    hubs = g.source_index[::RIG]
    assert np.all(hubs % RIG == 0)
    # keyframes every >= 2 m of travel, < 2 m + one step (first, last exempt)
    step_len = 2 * np.pi * 10 / 252
    arc = np.diff(kf_steps) * step_len
    assert np.all(arc[:-1] >= 2.0 - 1e-9) and np.all(arc[:-1] < 2.0 + step_len + 1e-9)
    assert kf_steps[0] == 0 and kf_steps[-1] == 251
    # edges: 3 rig edges per keyframe, len(kf)-1 traversal edges, >= 1 loop-closure link
    m = len(kf_steps)
    rig = [(u, v) for u, v in g.edges if g.step[u] == g.step[v]]
    assert len(rig) == 3 * m
    for e, (u, v) in enumerate(g.edges):
        if g.step[u] == g.step[v]:
            assert g.lengths[e] == pytest.approx(RIG_OFFSET_M)
    n_trav = m - 1
    n_link = g.num_edges - 3 * m - n_trav
    assert n_link >= 1
    # the traversal polyline passes through every intermediate robot position
    e0 = next(e for e, (u, v) in enumerate(g.edges) if g.step[u] == kf_steps[0] and g.step[v] == kf_steps[1])
    np.testing.assert_allclose(g.polylines[e0], poses[::RIG][kf_steps[0]:kf_steps[1] + 1, :3])
    # loop closure: a straight link between the last and first keyframe hubs
    last_hub, first_hub = (m - 1) * RIG, 0
    assert any(u == first_hub and v == last_hub for u, v in g.edges)


def test_rows_in_any_order_give_same_graph():
    poses, steps = loop_traversal(120)
    rng = np.random.default_rng(3)
    # shuffle the steps' rows among each other, keeping the camera order inside a step
    perm = np.lexsort((np.arange(len(poses)), rng.permutation(120)[steps]))
    assert not np.array_equal(perm, np.arange(len(poses)))
    g1 = build_graph(poses, steps)
    g2 = build_graph(poses[perm], steps[perm])
    np.testing.assert_array_equal(perm[g2.source_index], g1.source_index)
    np.testing.assert_array_equal(g2.poses, g1.poses)
    np.testing.assert_array_equal(g2.edges, g1.edges)
    np.testing.assert_allclose(g2.lengths, g1.lengths)


def test_yaw_keyframes_and_no_links_when_turning_in_place():
    # the robot turns on the spot by 3 rad in 30 steps, then drives 10 m
    turn = np.linspace(0, 3.0, 30)
    pos_turn = np.zeros((30, 3))
    pos_drive = np.stack([np.linspace(0.2, 10, 50), np.zeros(50), np.zeros(50)], 1)
    pos = np.concatenate([pos_turn, pos_drive])
    head = np.concatenate([turn, np.full(50, 3.0)])
    poses, steps = rig_capture(pos, head, cams=1)
    g = build_graph(poses, steps, GraphConfig(keyframe_yaw_rad=0.5, keyframe_dist_m=2.0))
    check_consistent(g)
    yaw_kf = np.unique(g.step[g.step < 30])
    # 0.103 rad a step: a keyframe every 5 steps (0.517 rad >= 0.5)
    np.testing.assert_array_equal(yaw_kf, [0, 5, 10, 15, 20, 25])
    # co-located keyframes are joined by the traversal only (no zero-detour links)
    assert g.num_edges == g.num_nodes - 1
    assert g.is_connected()


def test_steps_none_means_one_camera_per_step():
    pos, head = polyline_path([(0, 0), (10, 0)], 0.5)
    poses, _ = rig_capture(pos, head, cams=1)
    g = build_graph(poses, None, GraphConfig(keyframe_dist_m=2.0))
    assert np.array_equal(g.source_index, g.step)
    assert g.num_edges == g.num_nodes - 1 and g.is_connected()


def test_break_in_traversal_is_not_linked():
    a, ha = polyline_path([(0, 0), (20, 0)], 0.5)
    b, hb = polyline_path([(100, 0), (110, 0)], 0.5)
    poses, steps = rig_capture(np.concatenate([a, b]), np.concatenate([ha, hb]))
    g = build_graph(poses, steps)
    check_consistent(g)
    assert not g.is_connected()
    assert g.components()[0] == 2
    assert g.lengths.max() < 3.0  # nothing spans the 80 m jump
    big = g.largest_component()
    assert big.is_connected()
    assert big.poses[:, 0].max() < 21  # the longer (20 m) part
    check_consistent(big)
    # an explicit threshold above the jump links across it
    g2 = build_graph(poses, steps, GraphConfig(break_dist_m=100.0))
    assert g2.is_connected()


def test_figure_eight_revisit_links():
    t = np.linspace(0, 4 * np.pi, 800, endpoint=False)  # two laps
    x, y = 10 * np.sin(t), 10 * np.sin(t) * np.cos(t)
    pos = np.stack([x, y, np.zeros_like(x)], 1)
    head = np.arctan2(np.gradient(y), np.gradient(x))
    poses, steps = rig_capture(pos, head)
    cfg = GraphConfig(link_radius_m=1.0, max_link_per_node=2)
    g = build_graph(poses, steps, cfg)
    check_consistent(g)
    assert g.is_connected()
    rank = np.searchsorted(np.unique(g.step), g.step)  # keyframe order of each node
    links = [e for e, (u, v) in enumerate(g.edges) if abs(rank[u] - rank[v]) > 1]
    assert len(links) >= 5  # second lap linked to the first
    for e in links:
        assert g.lengths[e] <= 1.0 + 1e-9
        u, v = g.edges[e]
        assert abs(int(g.step[u]) - int(g.step[v])) > 50  # revisits, not neighbours
    # revisit links per hub capped
    link_deg = np.bincount(g.edges[links].reshape(-1), minlength=g.num_nodes)
    assert link_deg.max() <= 2


def test_bad_build_input():
    poses, steps = loop_traversal(20)
    with pytest.raises(GraphError, match="shape"):
        build_graph(poses[:, :6], steps)
    bad = poses.copy()
    bad[3, 0] = np.nan
    with pytest.raises(GraphError, match="row 3"):
        build_graph(bad, steps)
    bad = poses.copy()
    bad[5, 3:] = 0
    with pytest.raises(GraphError, match="row 5"):
        build_graph(bad, steps)
    with pytest.raises(GraphError, match="steps"):
        build_graph(poses, steps[:-1])
    with pytest.raises(GraphError, match="integers"):
        build_graph(poses, steps + 0.5)


# --------------------------------------------------------------------------- TopoGraph
def small_graph() -> TopoGraph:
    q = camera_quat_from_yaw(np.zeros(3))
    poses = np.concatenate([np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]], float), q], 1)
    polys = [np.array([[0, 0, 0], [0.5, 0.2, 0], [1, 0, 0]], float), np.array([[1, 0, 0], [1, 1, 0]], float)]
    return TopoGraph(poses=poses, source_index=np.array([4, 7, 9]), edges=np.array([[0, 1], [1, 2]]),
                     lengths=np.array([polyline_length(p) for p in polys]), polylines=polys,
                     scores={"total": np.array([0.1, 0.5, 0.9])}, step=np.array([1, 2, 3]))


def test_topograph_basics():
    g = small_graph()
    assert g.num_nodes == 3 and g.num_edges == 2
    np.testing.assert_array_equal(g.degree(), [1, 2, 1])
    nxg = g.to_networkx()
    assert nxg.number_of_nodes() == 3 and nxg.number_of_edges() == 2
    assert nxg.edges[1, 0]["index"] == 0
    assert nxg.edges[0, 1]["length"] == pytest.approx(2 * np.hypot(0.5, 0.2))
    rev = g.polyline(0, 1)
    np.testing.assert_allclose(rev, g.polylines[0][::-1])
    np.testing.assert_allclose(g.polyline(0, 0), g.polylines[0])
    with pytest.raises(GraphError, match="not an end"):
        g.polyline(0, 2)
    with pytest.raises(GraphError):
        g.polyline(5, 0)
    assert g.is_connected()
    sub = g.subgraph([0, 1])
    assert sub.num_edges == 1 and np.array_equal(sub.source_index, [4, 7])
    np.testing.assert_array_equal(sub.scores["total"], [0.1, 0.5])
    assert g.nbytes() > 3 * 7 * 8
    s = g.summary()
    assert s["nodes"] == 3 and s["components"] == 1


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d.update(edges=np.array([[0, 1], [1, 3]])), "outside"),
    (lambda d: d.update(edges=np.array([[1, 0], [1, 2]]), polylines=[d["polylines"][0][::-1], d["polylines"][1]]),
     "u < v"),
    (lambda d: d.update(lengths=np.array([1.0, 1.0])), "length"),
    (lambda d: d.update(polylines=[d["polylines"][0] + 0.01, d["polylines"][1]]), "start and end"),
    (lambda d: d.update(polylines=[d["polylines"][0]]), "polylines for"),
    (lambda d: d.update(source_index=np.array([1, 2])), "source_index"),
    (lambda d: d.update(scores={"total": np.array([0.0, np.nan, 1.0])}), "non-finite"),
    (lambda d: d["poses"].__setitem__((0, 3), 5.0), "norm"),
    (lambda d: d["poses"].__setitem__((1, 0), np.inf), "non-finite"),
    (lambda d: d.update(polylines=[d["polylines"][0][:1], d["polylines"][1]]), "k >= 2"),
])
def test_topograph_validation(mutate, match):
    g = small_graph()
    d = {"poses": g.poses.copy(), "source_index": g.source_index, "edges": g.edges, "lengths": g.lengths,
         "polylines": list(g.polylines), "scores": dict(g.scores), "step": g.step}
    mutate(d)
    with pytest.raises(GraphError, match=match):
        TopoGraph(**d)


def test_duplicate_edges_rejected():
    g = small_graph()
    with pytest.raises(GraphError, match="duplicate"):
        TopoGraph(poses=g.poses, source_index=g.source_index, edges=np.array([[0, 1], [0, 1]]),
                  lengths=np.array([g.lengths[0]] * 2), polylines=[g.polylines[0]] * 2)


def test_save_load_round_trip(tmp_path):
    poses, steps = loop_traversal(120)
    g = build_graph(poses, steps)
    g.scores["total"] = np.linspace(0, 1, g.num_nodes)
    g = TopoGraph(g.poses, g.source_index, g.edges, g.lengths, g.polylines, g.scores, g.step)
    path = g.save(tmp_path / "sub" / "graph.npz")
    assert path.exists() and not any(p.name.startswith(".graph-") for p in path.parent.iterdir())
    h = TopoGraph.load(path)
    np.testing.assert_array_equal(h.poses, g.poses)
    np.testing.assert_array_equal(h.source_index, g.source_index)
    np.testing.assert_array_equal(h.edges, g.edges)
    np.testing.assert_array_equal(h.lengths, g.lengths)
    np.testing.assert_array_equal(h.step, g.step)
    assert len(h.polylines) == len(g.polylines)
    for a, b in zip(h.polylines, g.polylines):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(h.scores["total"], g.scores["total"])
    # a graph without step or scores round-trips too
    bare = TopoGraph(g.poses, g.source_index, g.edges, g.lengths, g.polylines)
    h2 = TopoGraph.load(bare.save(tmp_path / "bare.npz"))
    assert h2.step is None and h2.scores == {}


def test_loaded_polylines_are_one_array_and_scores_read_when_asked(tmp_path):
    """A loaded graph holds its polylines as the file's one points array (views made when asked, not a
    list of E view objects) and, with ``lazy_scores``, reads its score terms from the file."""
    poses, steps = loop_traversal(120)
    g = build_graph(poses, steps)
    g = TopoGraph(g.poses, g.source_index, g.edges, g.lengths, g.polylines,
                  {"total": np.linspace(0, 1, g.num_nodes), "view_coverage": np.ones(g.num_nodes)}, g.step)
    path = g.save(tmp_path / "graph.npz")
    h = TopoGraph.load(path, lazy_scores=True)
    assert isinstance(h.polylines, FlatPolylines) and len(h.polylines) == g.num_edges
    for a, b in zip(h.polylines, g.polylines):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(h.polylines[-1], g.polylines[-1])
    assert [len(p) for p in h.polylines[1:3]] == [len(p) for p in g.polylines[1:3]]
    with pytest.raises(IndexError):
        h.polylines[g.num_edges]
    assert h.polyline(0, int(h.edges[0, 1]))[0].tolist() == g.polylines[0][-1].tolist()
    assert isinstance(h.scores, FileScores) and sorted(h.scores) == ["total", "view_coverage"]
    np.testing.assert_array_equal(h.scores["total"], g.scores["total"])
    assert "missing" not in h.scores and h.nbytes() == g.nbytes()
    again = TopoGraph.load(h.save(tmp_path / "again.npz"))  # saves from the flat form and lazy scores
    np.testing.assert_array_equal(again.flat_polylines()[0], g.flat_polylines()[0])
    np.testing.assert_array_equal(again.scores["view_coverage"], 1.0)
    path.unlink()  # a loaded map's file removed under it: a clear error, not a crash
    with pytest.raises(BundleError, match="cannot read score 'total'"):
        h.scores["total"]


def test_load_errors(tmp_path):
    with pytest.raises(BundleError, match="not found"):
        TopoGraph.load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(BundleError, match="junk.npz"):
        TopoGraph.load(tmp_path / "junk.npz")
    # pickled object arrays are refused
    np.savez(tmp_path / "obj.npz", format=np.array("lamp-graph/1"), poses=np.array([{"a": 1}], dtype=object))
    with pytest.raises(BundleError, match="obj.npz"):
        TopoGraph.load(tmp_path / "obj.npz")
    g = small_graph()
    p = g.save(tmp_path / "g.npz")
    with np.load(p) as z:
        d = {k: z[k] for k in z.files}
    d["poly_points"] = d["poly_points"] + 1.0
    np.savez(tmp_path / "moved.npz", **d)
    with pytest.raises(BundleError, match="moved.npz.*start and end"):
        TopoGraph.load(tmp_path / "moved.npz")
    d["format"] = np.array("other/9")
    np.savez(tmp_path / "fmt.npz", **d)
    with pytest.raises(BundleError, match="format"):
        TopoGraph.load(tmp_path / "fmt.npz")

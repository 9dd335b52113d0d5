import networkx as nx
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from lamp_core import planner as planner_mod
from lamp_core.driven import GraphPoint, route_between
from lamp_core.errors import QueryError
from lamp_core.geometry import camera_quat_from_yaw
from lamp_core.graph import GraphError, TopoGraph
from lamp_core.planner import Planner, PlannerConfig


RIG4 = [0.0, np.pi / 2, np.pi, 3 * np.pi / 2]


def make_planner(field, graph, rig=RIG4, **cfg):
    mu, kappa = field.predict(graph.poses)
    return Planner(field, graph, mu, kappa, PlannerConfig(**cfg), rig_offsets=rig)


def start_pose(x, y):
    return np.concatenate([[x, y, 1.2], camera_quat_from_yaw(0.0)])


def test_coarse_best_node_matches_brute_force(toy_field, toy_graph):
    p = make_planner(toy_field, toy_graph, edge_support_m=0.0)
    rng = np.random.default_rng(0)
    for _ in range(5):
        z = rng.normal(size=32).astype(np.float32)
        z /= np.linalg.norm(z)
        best, best_s = -1, -np.inf
        for i in range(toy_graph.num_nodes):  # one field evaluation per node and heading, no cache
            for off in RIG4:
                R = Rotation.from_euler("z", off) * Rotation.from_quat(toy_graph.poses[i, 3:])
                pose = np.concatenate([toy_graph.poses[i, :3], R.as_quat()])[None]
                with torch.no_grad():
                    mu, _ = toy_field(torch.as_tensor(pose, dtype=torch.float32))
                s = float(mu[0].numpy() @ z)
                if s > best_s:
                    best, best_s = i, s
        res = p.query(z, start_pose(0, 0))
        assert res.goal_node == best
        assert res.node_scores[best] == pytest.approx(best_s, abs=1e-5)


def test_route_is_shortest_against_networkx_dijkstra(toy_field, toy_graph):
    p = make_planner(toy_field, toy_graph)
    G = toy_graph.to_networkx()
    for s, g in [(0, 35), (5, 30), (7, 7), (12, 23)]:
        route = p.route(s, g)
        assert route[0] == s and route[-1] == g
        length = sum(G.edges[a, b]["length"] for a, b in zip(route[:-1], route[1:]))
        assert length == pytest.approx(nx.dijkstra_path_length(G, s, g, weight="length"))


def test_query_paths_follow_edges_and_fine_improves(toy_field, toy_graph):
    p = make_planner(toy_field, toy_graph, fine=True)  # the fine stage is off by default
    z = np.random.default_rng(3).normal(size=32).astype(np.float32)
    res = p.query(z, start_pose(0.3, 0.1))
    # The start snaps onto the edge 0-1 at (0.3, 0); the route leaves it by one of its ends.
    assert res.start_node in (0, 1) and res.coarse_nodes[0] == res.start_node
    # Waypoints: the start, its point on the graph, then the traversed polylines of the route's edges.
    np.testing.assert_allclose(res.coarse_waypoints[0], [0.3, 0.1, 1.2])
    np.testing.assert_allclose(res.coarse_waypoints[1], [0.3, 0.0, 1.2])
    # ... to the graph's point nearest the goal (lamp_core.driven; tests/core/test_driven.py).
    gp = p.locate(res.goal_pose[:3])
    np.testing.assert_allclose(res.coarse_waypoints[-1], gp.point)
    assert res.coarse_length_m >= np.linalg.norm(gp.point[:2] - [0.3, 0.1]) - 1e-9
    # The fine stage never ends worse than the best node itself and stays near visited positions.
    assert res.goal_score >= res.node_scores[res.goal_node] - 1e-5
    d = np.min(np.linalg.norm(p.visited - res.goal_pose[:3], axis=1))
    assert d <= PlannerConfig().max_offset_from_visited_m + 1e-6
    np.testing.assert_allclose(res.fine_poses[-1], res.goal_pose)
    np.testing.assert_allclose(res.fine_poses[0, :3], gp.point)
    assert np.linalg.norm(res.goal_pose[3:]) == pytest.approx(1.0)
    # Candidates are distinct places, best first.
    assert res.candidates[0].node == res.goal_node
    scores = [c.score for c in res.candidates]
    assert scores == sorted(scores, reverse=True)


def test_query_is_deterministic_and_no_fine(toy_field, toy_graph):
    p = make_planner(toy_field, toy_graph, fine=True)
    z = np.ones(32, np.float32)
    a = p.query(z, start_pose(1, 1))
    b = p.query(z, start_pose(1, 1))
    np.testing.assert_allclose(a.goal_pose, b.goal_pose)
    c = p.query(z, start_pose(1, 1), PlannerConfig(fine=False, approach_m=0.0))
    np.testing.assert_allclose(c.goal_pose[:3], toy_graph.poses[c.goal_node, :3])
    assert c.goal_score == pytest.approx(c.node_scores[c.goal_node])


def test_single_heading_uses_stored_poses(toy_field, toy_graph):
    p = make_planner(toy_field, toy_graph, coarse_headings=1)
    z = np.random.default_rng(5).normal(size=32).astype(np.float32)
    z /= np.linalg.norm(z)
    mu, _ = toy_field.predict(toy_graph.poses)
    res = p.query(z, start_pose(0, 0), PlannerConfig(coarse_headings=1, fine=False, approach_m=0.0))
    assert res.goal_node == int(np.argmax(mu @ z))
    np.testing.assert_allclose(res.goal_pose, toy_graph.poses[res.goal_node])


def test_refine_does_not_touch_field_parameters(toy_field, toy_graph):
    before = [q.detach().clone() for q in toy_field.parameters()]
    p = make_planner(toy_field, toy_graph)
    p.query(np.ones(32, np.float32), start_pose(0, 0))
    for a, b in zip(before, toy_field.parameters()):
        assert torch.equal(a, b)
        assert b.grad is None


def test_bad_goal_and_pose(toy_field, toy_graph):
    p = make_planner(toy_field, toy_graph)
    with pytest.raises(QueryError) as e:
        p.query(np.ones(31, np.float32), start_pose(0, 0))
    assert e.value.code == "WRONG_DIMENSION"
    with pytest.raises(QueryError) as e:
        p.query(np.zeros(32, np.float32), start_pose(0, 0))
    assert e.value.code == "BAD_GOAL"
    with pytest.raises(QueryError) as e:
        p.query(np.ones(32, np.float32), np.array([np.nan] * 7))
    assert e.value.code == "BAD_POSE"


def test_no_route_between_components(toy_field):
    pos = np.array([[0, 0, 1.2], [1, 0, 1.2], [10, 0, 1.2], [11, 0, 1.2]], float)
    poses = np.concatenate([pos, camera_quat_from_yaw(np.zeros(4))], 1)
    polys = [pos[[0, 1]], pos[[2, 3]]]
    g = TopoGraph(poses=poses, source_index=np.arange(4), edges=np.array([[0, 1], [2, 3]]),
                  lengths=np.array([1.0, 1.0]), polylines=polys)
    p = make_planner(toy_field, g)
    with pytest.raises(QueryError) as e:
        p.route(0, 3)
    assert e.value.code == "NO_VALID_ROUTE"


def test_planner_config_validation():
    with pytest.raises(ValueError, match="n_candidates"):
        PlannerConfig(n_candidates=0)
    with pytest.raises(ValueError, match="lambda_dist"):
        PlannerConfig(lambda_dist=-1.0)
    with pytest.raises(QueryError, match="unknown planner option"):
        PlannerConfig().replace(bogus=1)


def test_edge_support_points_between_nodes(toy_field, toy_graph):
    p = make_planner(toy_field, toy_graph, edge_support_m=0.5)
    assert len(p.sup_pos) == 3 * toy_graph.num_edges  # arcs 0.5, 1.0, 1.5 on each 2 m edge
    rng = np.random.default_rng(7)
    used_support = 0
    for _ in range(10):
        z = rng.normal(size=32).astype(np.float32)
        z /= np.linalg.norm(z)
        res = p.query(z, start_pose(0, 0), PlannerConfig(edge_support_m=0.5, fine=False, approach_m=0.0))
        best_support = float((p.exact_coarse_means()[2] @ z).max())
        best_node = float(res.node_scores.max())
        # The coarse goal is the best of nodes and support points (brute force over both caches).
        assert res.goal_score == pytest.approx(max(best_support, best_node), abs=1e-6)
        if best_support > best_node:
            used_support += 1
            # The coarse path runs along the edge to the support point itself (the goal, on the graph).
            end = res.fine_poses[-1, :3]
            np.testing.assert_allclose(res.coarse_waypoints[-1], end, atol=1e-9)
            assert res.fine_length_m == pytest.approx(0.0, abs=1e-9)
            d_edge = min(np.linalg.norm(np.cross(pl[-1] - pl[0], pl[0] - end)) / np.linalg.norm(pl[-1] - pl[0])
                         for pl in toy_graph.polylines)
            assert d_edge < 1e-6  # the support point lies on a traversed edge
    assert used_support > 0


def test_rig_offsets_and_forced_headings(toy_field, toy_graph):
    p = make_planner(toy_field, toy_graph, rig=[0.0])
    assert p.index.H == 1 and p.exact_coarse_means()[0].shape[1] == 1
    p = make_planner(toy_field, toy_graph, coarse_headings=6)
    np.testing.assert_allclose(p.heading_offsets, np.arange(6) * np.pi / 3)


class _PeakField(torch.nn.Module):
    """Synthetic field with a known optimum: μ turns from ``a`` towards ``b`` near ``peak`` (x, y)."""

    def __init__(self, peak, dim=32, width=3.0):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))  # a parameter, so the planner finds a device
        self.peak = torch.tensor(peak, dtype=torch.float32)
        self.a = torch.nn.functional.one_hot(torch.tensor(0), dim).float()
        self.b = torch.nn.functional.one_hot(torch.tensor(1), dim).float()
        self.width = width

    def forward(self, poses):
        poses = poses.float()
        g = torch.exp(-((poses[:, :2] - self.peak) ** 2).sum(1) / self.width ** 2)[:, None]
        mu = torch.nn.functional.normalize(self.a * (1 - g) + self.b * g + 0 * self.w, dim=-1)
        return mu, torch.zeros(len(poses))

    def predict(self, poses):
        with torch.no_grad():
            mu, lk = self(torch.as_tensor(np.asarray(poses), dtype=torch.float32))
        return mu.numpy(), np.exp(lk.numpy())


def test_gradient_refinement_moves_toward_known_optimum(toy_graph):
    """The paper's Adam refinement (refine_steps > 0) climbs the field towards its optimum, and with a
    steep distance penalty λ stays put."""
    node = toy_graph.poses[14]
    peak = node[:2] + np.array([1.5, 0.0])  # 1.5 m from the node, within max_offset_from_visited_m
    field = _PeakField(peak.tolist())
    base = dict(fine=True, n_candidates=1, candidate_radius_m=1e-3, refine_top=1, max_offset_from_visited_m=5.0,
                edge_support_m=0.0, coarse_headings=1, candidate_yaws=1, approach_m=0.0)
    z = np.eye(32, dtype=np.float32)[1]
    start = start_pose(*toy_graph.poses[0, :2])
    p = make_planner(field, toy_graph, rig=[0.0], **base)
    x0 = p.query(z, start, PlannerConfig(**base, refine_steps=0)).goal_pose[:2]
    x1 = p.query(z, start, PlannerConfig(**base, refine_steps=60, refine_lr=0.1, lambda_dist=0.0)).goal_pose[:2]
    x5 = p.query(z, start, PlannerConfig(**base, refine_steps=60, refine_lr=0.1, lambda_dist=5.0)).goal_pose[:2]
    d0, d1, d5 = (float(np.linalg.norm(x - peak)) for x in (x0, x1, x5))
    assert d1 < 0.5 * d0, (d0, d1)
    assert d5 > d1  # λ = 5 per metre outweighs the field's gradient here


def test_found_accepts_present_and_rejects_synthetic_absent_goal(tiny_site):
    """On the tiny site: a placed object's own description is found; a random direction of the
    embedding space (no object of the site looks like it) is "not on this map"."""
    from lamp_core.bundle import load_bundle
    from lamp_core.encoders import get_encoder

    m = load_bundle(tiny_site["bundle"])
    enc = get_encoder(m.encoder_id)
    s = np.asarray(tiny_site["truth"]["starts"][0], float)
    start = np.concatenate([s[:3], camera_quat_from_yaw(s[3])])
    large = [o for o in tiny_site["truth"]["objects"] if o["size_class"] == "large"]
    present = m.query(enc.embed_text([large[0]["sensor_description"]])[0], start)
    z = np.random.default_rng(0).normal(size=m.dim).astype(np.float32)
    absent = m.query(z / np.linalg.norm(z), start)
    assert 0.0 <= absent.confidence < 0.5 <= present.confidence <= 1.0
    assert present.found and not absent.found
    assert absent.goal_pose.shape == (7,) and len(absent.candidates) >= 1  # still a best guess
    # the threshold is per query
    strict = m.query(enc.embed_text([large[0]["sensor_description"]])[0], start,
                     found_threshold=min(1.0, present.confidence + 1e-6))
    assert not strict.found and strict.confidence == pytest.approx(present.confidence)


def test_splat_region_restricts_the_goal_to_the_best_cell(toy_field, toy_graph):
    """With a load-time splat grid, the goal is the best coarse pose within range of the goal's best
    splat cell; every pose of that region is within ``coarse_splat_range_m`` of the cell."""
    p = make_planner(toy_field, toy_graph, coarse_splat_cell_m=1.0, coarse_splat_range_m=3.0, approach_m=0.0)
    assert p.splat is not None and p.splat.n_cells > 0
    rng = np.random.default_rng(7)
    for _ in range(5):
        z = rng.normal(size=32).astype(np.float32)
        z /= np.linalg.norm(z)
        mn, ms = p.splat_region(z)
        tgt = p.splat.centres[int(np.argmax(p.splat.emb @ z))]
        assert (np.linalg.norm(p.node_pos[mn, :2] - tgt, axis=1) <= 3.0 + 1e-9).all()
        res = p.query(z, start_pose(0, 0))
        allowed = np.concatenate([p.node_pos[mn], p.sup_pos[ms]])[:, :2]
        assert np.min(np.linalg.norm(allowed - res.goal_pose[:2], axis=1)) < 1e-6
        sims = p.heading_similarities(z).max(1)
        assert res.goal_score >= sims[mn].max() - 1e-6  # the best of the region (a support point may beat it)
    assert make_planner(toy_field, toy_graph).splat is None  # off by default


def test_approach_step_moves_the_goal_along_its_optical_axis(toy_field, toy_graph):
    """The fine stage's last step: the goal goes ``approach_m`` on along its camera's optical axis,
    keeps its orientation, height, score and κ, stays within ``max_offset_from_visited_m`` of a
    visited position, and the fine path ends there."""
    from lamp_core.geometry import yaw_from_camera_quat

    p = make_planner(toy_field, toy_graph)
    rng = np.random.default_rng(11)
    for _ in range(5):
        z = rng.normal(size=32).astype(np.float32)
        z /= np.linalg.norm(z)
        view = p.query(z, start_pose(0, 0), PlannerConfig(approach_m=0.0))
        res = p.query(z, start_pose(0, 0))  # default: 2 m
        assert PlannerConfig().approach_m == 2.0
        yaw = float(yaw_from_camera_quat(view.goal_pose[3:]))
        want = view.goal_pose[:2] + 2.0 * np.array([np.cos(yaw), np.sin(yaw)])
        d_vis = np.min(np.linalg.norm(p.visited - np.array([*want, view.goal_pose[2]]), axis=1))
        if d_vis <= 2.0:  # the step is not cut short by the visited-space bound
            np.testing.assert_allclose(res.goal_pose[:2], want, atol=1e-9)
        np.testing.assert_allclose(res.goal_pose[2:], view.goal_pose[2:])
        assert np.min(np.linalg.norm(p.visited - res.goal_pose[:3], axis=1)) <= 2.0 + 1e-9
        assert (res.goal_score, res.goal_kappa, res.goal_node) == (view.goal_score, view.goal_kappa, view.goal_node)
        np.testing.assert_allclose(res.fine_poses[-1], res.goal_pose)
        # The fine path runs from the graph's point nearest the goal to the goal (tests/core/test_driven.py).
        assert res.fine_length_m == pytest.approx(float(np.linalg.norm(p.locate(res.goal_pose).point[:2]
                                                                       - res.goal_pose[:2])))
        assert res.fine_length_m <= 2.0 + 1e-9
    # Far from every visited position the step is pulled back to the bound.
    out = p.approach_view(np.concatenate([[5.0, -1.0, 1.2], camera_quat_from_yaw(-np.pi / 2)]),
                          PlannerConfig(approach_m=10.0, max_offset_from_visited_m=1.5))
    assert np.min(np.linalg.norm(p.visited - out[:3], axis=1)) == pytest.approx(1.5)
    with pytest.raises(ValueError, match="approach_m"):
        PlannerConfig(approach_m=-1.0)


def test_route_polyline_is_the_edges_polylines_oriented_along_the_route(toy_field, toy_graph):
    p = Planner(toy_field, toy_graph, config=PlannerConfig(coarse_sketch_dims=0))
    rng = np.random.default_rng(3)
    for _ in range(20):
        s, g = (int(x) for x in rng.integers(0, toy_graph.num_nodes, 2))
        nodes = p.route(s, g)
        want = [p.node_pos[nodes[0]][None]]
        for a, b in zip(nodes[:-1], nodes[1:]):
            e = next(i for i, (u, v) in enumerate(toy_graph.edges.tolist()) if {u, v} == {a, b})
            want.append(toy_graph.polyline(e, a)[1:])
        np.testing.assert_array_equal(p.route_polyline(nodes), np.concatenate(want, 0))
    far = [0, int(np.argmax(np.linalg.norm(p.node_pos - p.node_pos[0], axis=1)))]
    with pytest.raises(GraphError, match="not joined"):
        p.route_polyline(far)


def test_route_trees_kept_within_their_byte_bound(toy_field, toy_graph, monkeypatch):
    """Dijkstra trees are kept for the most recent start nodes, at most ROUTE_CACHE_BYTES of them
    (4 bytes a node), least recently used dropped first; the routes stay the same."""
    monkeypatch.setattr(planner_mod, "ROUTE_CACHE_BYTES", 4 * toy_graph.num_nodes * 3)
    p = Planner(toy_field, toy_graph)
    fresh = Planner(toy_field, toy_graph)
    assert p._sp_cache_most == 3 and p._node_tree is None  # the 3-D node tree waits for its first use
    for s in (0, 1, 2, 0, 3):
        p.shortest_paths(s)
    assert list(p._sp_cache) == [2, 0, 3]  # 1 was the least recently used
    for s in range(toy_graph.num_nodes):
        assert p.route(s, toy_graph.num_nodes - 1) == fresh.route(s, toy_graph.num_nodes - 1)
    assert len(p._sp_cache) == 3 and p.route_cache_reserve == 0
    assert Planner(toy_field, toy_graph).route_cache_reserve == 4 * toy_graph.num_nodes * 3  # empty: all its bound
    assert p.nearest_node(toy_graph.poses[5, :3]) == 5 and p._node_tree is not None


def test_tree_distances_are_dijkstras_own_numbers(toy_field):
    """Distances computed from a kept predecessor tree equal scipy's Dijkstra distances bit for bit
    (the same additions, root outwards), unreachable nodes inf, on a graph of irregular lengths and
    two components."""
    from scipy.sparse.csgraph import dijkstra

    rng = np.random.default_rng(7)
    n = 40
    pos = np.concatenate([rng.random((n, 2)) * 20, np.full((n, 1), 1.2)], 1)
    edges = sorted({(min(a, b), max(a, b)) for a, b in rng.integers(0, 30, size=(70, 2)) if a != b}
                   | {(30 + i, 31 + i) for i in range(9)})  # nodes 30..39: a second component
    polys = [np.stack([pos[a], (pos[a] + pos[b]) / 2 + [0.3, -0.2, 0.0], pos[b]]) for a, b in edges]
    lengths = [float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) for p in polys]
    poses = np.concatenate([pos, camera_quat_from_yaw(np.zeros(n))], 1)
    g = TopoGraph(poses=poses, source_index=np.arange(n), edges=np.array(edges), lengths=np.array(lengths),
                  polylines=polys)
    p = Planner(toy_field, g)
    A = g.adjacency(weighted=True, eps=1e-9)
    for s in (0, 5, 17, 33):
        dist, pred = p.shortest_paths(s)
        want, want_pred = dijkstra(A, directed=False, indices=s, return_predecessors=True)
        assert [dist[i] for i in range(n)] == want.tolist()  # exact, inf included
        np.testing.assert_array_equal(pred, want_pred)
        for t in range(n):
            assert (dist.path(t) is None) == (not np.isfinite(want[t]))


def test_a_start_inside_an_edge_is_one_search_with_the_two_ends_answer(toy_field, toy_graph):
    """A route from a point inside an edge, found by one Dijkstra from the point, costs what the best
    of the two ends' searches gives (every start inside an edge of the fixture, goals at every node
    and inside other edges), and follows the graph."""
    p = Planner(toy_field, toy_graph)
    rng = np.random.default_rng(11)
    for e in range(0, toy_graph.num_edges, 3):
        L = float(p.locator.lengths[e])
        a = GraphPoint(e, L * 0.3, np.zeros(3), 0.0)
        for goal in [GraphPoint(-1, 0.0, toy_graph.poses[n, :3], 0.0, n) for n in range(0, toy_graph.num_nodes, 5)] + \
                [GraphPoint(int(f), float(p.locator.lengths[f]) * 0.6, np.zeros(3), 0.0)
                 for f in rng.integers(0, toy_graph.num_edges, 4)]:
            one = route_between(p.locator, toy_graph.polylines, p.shortest_paths, p.route_polyline, a, goal,
                                p.route, p.point_tree)
            two = route_between(p.locator, toy_graph.polylines, p.shortest_paths, p.route_polyline, a, goal,
                                p.route)
            assert one.length_m == pytest.approx(two.length_m, abs=1e-6)
            for u, v in zip(one.nodes, one.nodes[1:]):
                p.locator.edges_between(np.array([u]), np.array([v]))  # raises unless joined by an edge

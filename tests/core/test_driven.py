"""The driven graph (lamp_core.driven): starts mid-edge on a sparse graph are on the map, the route
leaves from the start's nearest graph point, the coarse path ends at the graph's point nearest the
goal and the fine path is only the step from there, for every kind of goal."""

import numpy as np
import pytest

from lamp_core.driven import EdgeLocator
from lamp_core.geometry import camera_quat_from_yaw
from lamp_core.graph import TopoGraph
from lamp_core.lampmap import LampMap
from lamp_core.planner import PlannerConfig
from lamp_core.query import run_query

from sites import DIM, SpotField, unit

Z = 1.2


def _line(a, b, step=1.0):
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
    return a + (b - a) * np.linspace(0, 1, n + 1)[:, None]


def sparse_graph() -> TopoGraph:
    """Three nodes tens of metres apart, as a sparse sampled graph has them: A (0, 0) -80 m- B (80, 0)
    -60 m- C (80, 60); each edge carries the polyline the robot drove (a point a metre)."""
    pos = np.array([[0.0, 0.0, Z], [80.0, 0.0, Z], [80.0, 60.0, Z]])
    poses = np.concatenate([pos, camera_quat_from_yaw(np.array([0.0, np.pi / 2, np.pi / 2]))], 1)
    polys = [_line(pos[0], pos[1]), _line(pos[1], pos[2])]
    lengths = [float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) for p in polys]
    return TopoGraph(poses=poses, source_index=np.arange(3), edges=np.array([[0, 1], [1, 2]]),
                     lengths=np.array(lengths), polylines=polys)


def sparse_map(spots, keyframes=None) -> LampMap:
    meta = {"site": "sparse", "level": "L1", "elevation": 0.0, "encoder": "test:enc", "embedding_dim": DIM}
    return LampMap(meta, SpotField(spots), sparse_graph(), keyframes=keyframes)


def brute_nearest(graph: TopoGraph, xy) -> tuple[np.ndarray, float]:
    """The nearest point of the graph's nodes and polylines to ``xy`` by projecting on every segment."""
    xy = np.asarray(xy, float)[:2]
    best, bd = None, np.inf
    for pl in graph.polylines:
        a, b = pl[:-1], pl[1:]
        ab = (b - a)[:, :2]
        t = np.clip(((xy - a[:, :2]) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-18), 0, 1)
        q = a + (b - a) * t[:, None]
        d = np.linalg.norm(q[:, :2] - xy, axis=1)
        i = int(np.argmin(d))
        if d[i] < bd:
            best, bd = q[i], float(d[i])
    return best, bd


def test_locator_matches_brute_force_on_random_polylines():
    rng = np.random.default_rng(0)
    nodes = rng.uniform(0, 50, size=(6, 3))
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5], [0, 5]])
    polys = []
    for u, v in edges:  # a wiggly driven line between the ends, with segments of very different lengths
        mid = (nodes[u] + nodes[v]) / 2 + rng.normal(0, 4, 3)
        polys.append(np.concatenate([_line(nodes[u], mid, 7.0), _line(mid, nodes[v], 0.3)[1:]]))
    graph = TopoGraph(poses=np.concatenate([nodes, np.tile([0, 0, 0, 1.0], (6, 1))], 1),
                      source_index=np.arange(6), edges=edges,
                      lengths=np.array([np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p in polys]),
                      polylines=polys)
    loc = EdgeLocator(graph.poses[:, :3], graph.edges, graph.polylines)
    for xy in rng.uniform(-20, 70, size=(200, 2)):
        gp = loc.locate(xy)
        q, d = brute_nearest(graph, xy)
        assert gp.distance_m == pytest.approx(d, abs=1e-9)
        np.testing.assert_allclose(gp.point[:2], q[:2], atol=1e-6)
        # arc is the distance along the edge's polyline from its u end to the point
        pl = graph.polylines[gp.edge]
        piece = loc.piece(pl, gp.edge, 0.0, gp.arc)
        np.testing.assert_allclose(piece[-1, :2], gp.point[:2], atol=1e-6)


def test_a_start_mid_edge_40_m_from_either_node_is_on_the_map_and_the_route_starts_there():
    m = sparse_map([(80.0, 58.0, 5)])
    start = {"position": {"x": 40.0, "y": 0.5, "z": 0.0}, "yaw": 0.0}
    assert np.linalg.norm(m.graph.poses[:, :2] - [40.0, 0.5], axis=1).min() == pytest.approx(40.0, abs=0.01)
    a = run_query(m, {"goal": {"embedding": unit(5).tolist()}, "start": start})  # default options: 25 m
    assert a["start"]["distance_to_graph_m"] == pytest.approx(0.5, abs=1e-3)
    wp = np.array([[w["pose"]["position"]["x"], w["pose"]["position"]["y"]] for w in a["coarse_path"]["waypoints"]])
    np.testing.assert_allclose(wp[0], [40.0, 0.5], atol=1e-3)  # the start
    np.testing.assert_allclose(wp[1], [40.0, 0.0], atol=1e-3)  # onto the edge at its nearest point
    assert a["coarse_path"]["node_ids"] == [1, 2] or a["coarse_path"]["node_ids"] == [1]
    # 0.5 m onto the edge, 40 m to B, then up B-C to the goal's nearest graph point (about y = 58 + 2)
    assert 0.5 + 40.0 + 56.0 < a["coarse_path"]["length_m"] < 0.5 + 40.0 + 60.0 + 1e-6
    far = {"position": {"x": 40.0, "y": 30.0, "z": 0.0}, "yaw": 0.0}  # 30 m from every driven point
    from lamp_core.errors import QueryError

    with pytest.raises(QueryError) as e:
        run_query(m, {"goal": {"embedding": unit(5).tolist()}, "start": far})
    assert e.value.code == "START_OFF_MAP" and "30.0 m from the driven graph" in str(e.value)


def test_same_edge_start_and_goal_route_along_the_edge_only():
    m = sparse_map([(30.0, 0.0, 5)])
    a = run_query(m, {"goal": {"embedding": unit(5).tolist()},
                      "start": {"position": {"x": 60.0, "y": 0.0, "z": 0.0}, "yaw": np.pi}})
    # neither end node is driven through: 60 -> ~30 along A-B
    assert a["coarse_path"]["node_ids"] == []
    assert a["coarse_path"]["length_m"] < 32.5


@pytest.mark.parametrize("kind", ["node", "support", "keyframe"])
def test_coarse_path_ends_at_the_graph_point_nearest_the_goal(kind):
    kf = None
    if kind == "node":
        spots = [(80.0, 60.0, 5)]  # at node C
    elif kind == "support":
        spots = [(80.0, 31.0, 5)]  # mid-edge B-C, 30 m from either node
    else:
        spots = []  # the field knows nothing of unit(5): only a stored keyframe does
        kf = (np.concatenate([[80.3, 22.0, Z], camera_quat_from_yaw(0.0)])[None], unit(5)[None])
    m = sparse_map(spots, keyframes=kf)
    cfg = PlannerConfig()
    start = np.concatenate([[10.0, 0.2, Z], camera_quat_from_yaw(0.0)])
    res = m.planner.query(unit(5), start, cfg)
    if kind == "node":
        assert res.candidates[0].node == 2
    end = res.coarse_waypoints[-1]
    q, d = brute_nearest(m.graph, res.goal_pose)
    np.testing.assert_allclose(end[:2], q[:2], atol=1e-6)  # the graph's point nearest the goal
    np.testing.assert_allclose(res.fine_poses[0, :3], end, atol=1e-9)  # the fine path starts there
    np.testing.assert_allclose(res.fine_poses[-1], res.goal_pose)
    # The fine path is only the approach step and the offset from the graph: metres, not tens of metres.
    view_offset = brute_nearest(m.graph, kf[0][0] if kind == "keyframe" else res.candidates[0].pose)[1]
    assert res.fine_length_m <= cfg.approach_m + view_offset + 1e-6
    assert res.fine_length_m == pytest.approx(d, abs=1e-6)
    # The coarse path is the driven route: 0.2 m onto A-B, along it, then up B-C
    assert res.coarse_length_m == pytest.approx(0.2 + 70.0 + end[1], abs=1e-6)

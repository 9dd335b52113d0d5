"""A 100k-node level: builds in reasonable time, colours update in place."""

from __future__ import annotations

import time

import numpy as np

from web_fakes import DIM, FakeBackend, FakeGraph, FakeMap
from lamp_core.geometry import camera_quat_from_yaw
from web import ViewerConfig, start_viewer

N = 100_000


def big_map() -> FakeMap:
    """A random walk of 100k nodes over ~1.5 km, 1.6 km from the origin (city scale)."""
    rng = np.random.default_rng(0)
    steps = rng.normal(size=(N, 2)) * 2.0
    xy = np.cumsum(steps, 0)
    xy = (xy - xy.min(0)) / np.ptp(xy, 0) * 1500.0 + 1600.0
    pos = np.concatenate([xy, np.full((N, 1), 1.2)], 1)
    poses = np.concatenate([pos, camera_quat_from_yaw(rng.uniform(-np.pi, np.pi, N))], 1)
    edges = np.stack([np.arange(N - 1), np.arange(1, N)], 1)
    polylines = [np.stack([pos[u], pos[v]]) for u, v in edges]
    mu = rng.normal(size=(N, DIM)).astype(np.float32)
    mu /= np.linalg.norm(mu, axis=1, keepdims=True)
    return FakeMap("city", "L1", FakeGraph(poses, edges, polylines), traversal=None, mu=mu)


def test_100k_nodes_build_and_recolour_in_place(connect):
    backend = FakeBackend([big_map()])
    v = start_viewer(backend, port=0, config=ViewerConfig(heatmap_max_cells=10_000))
    try:
        t0 = time.perf_counter()
        s = connect(v)  # a browser opens it: its view is built (nodes, edges, traversed-area floor)
        t_build = time.perf_counter() - t0
        nodes = s.layers.level.nodes
        assert len(nodes.points) == N and nodes.precision == "float32"
        assert len(s.layers.level.edges.points) == N - 1
        # float32 after recentring keeps millimetres on a site 3 km from the origin.
        err = np.abs(s.frame.to_world(np.asarray(nodes.points, np.float64)) -
                     backend.get_map("city", "L1").graph.poses[:, :3])
        assert err.max() < 1e-3
        assert s.layers.floor.kind == "traversed area"
        assert t_build < 30.0, f"building a 100k-node level took {t_build:.1f} s"

        t0 = time.perf_counter()
        resp = s.run_query("a bus stop")
        t_query = time.perf_counter() - t0
        assert s.layers.level.nodes is nodes  # same scene node: colours changed in place
        sims = np.asarray(resp["node_scores"])
        cols = np.asarray(nodes.colors)
        order = np.argsort(sims)
        assert np.all(np.diff(cols[order, 1].astype(int)) >= 0)
        assert s.heatmap["sims"].size <= 10_000
        assert t_query < 20.0, f"query + drawing on 100k nodes took {t_query:.1f} s"

        t0 = time.perf_counter()
        nodes.colors = np.zeros((N, 3), np.uint8)
        t_colors = time.perf_counter() - t0
        assert t_colors < 2.0
    finally:
        v.stop()

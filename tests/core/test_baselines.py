"""Grid and node baselines (lamp_core.baselines) on the tiny site: the splat against a
brute-force frustum test, the node map against a brute-force best match, memory matching."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lamp_core.baselines import (GridConfig, GridMap, NodeMap, Router, frustum_pairs, graph_file_nbytes,
                                 grid_shape, match_grid_cells, match_node_count, ram_nbytes, resident_nbytes)
from lamp_core.geometry import wrap_angle, yaw_from_camera_quat
from lamp_core.sim import segments_hit_boxes


@pytest.fixture(scope="module")
def site(tiny_site):
    from lamp_core.bundle import load_bundle
    from lamp_core.capture import read_capture
    from lamp_core.graph import build_graph

    cap = read_capture(tiny_site["capture"])
    truth = tiny_site["truth"]
    m = load_bundle(tiny_site["bundle"])
    boxes = np.array([[*o["min"][:2], *o["max"][:2]] for o in truth["obstacles"]])
    lo, hi = np.array(truth["bounds"]["min"]), np.array(truth["bounds"]["max"])
    full = build_graph(cap.poses, cap.steps)
    return {"cap": cap, "truth": truth, "map": m, "boxes": boxes, "lo": lo, "hi": hi,
            "yaw": yaw_from_camera_quat(cap.poses[:, 3:]), "full": full.largest_component()}


def brute_force_cells(p, yaw, origin, shape, cfg, boxes) -> set[int]:
    """Every cell of the grid tested on its own: range, field of view, occlusion."""
    ny, nx = shape
    iy, ix = np.mgrid[0:ny, 0:nx]
    cells = (iy * nx + ix).ravel()
    centre = np.stack([origin[0] + (ix.ravel() + 0.5) * cfg.cell_m, origin[1] + (iy.ravel() + 0.5) * cfg.cell_m], 1)
    d = centre - p[:2]
    r = np.linalg.norm(d, axis=1)
    ok = r <= cfg.range_m
    ok &= d @ np.array([math.cos(yaw), math.sin(yaw)]) >= r * math.cos(math.radians(cfg.hfov_deg) / 2)
    # (the same as |bearing - yaw| <= hfov/2, away from the boundary's rounding)
    wide = np.abs(wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - yaw)) <= math.radians(cfg.hfov_deg) / 2 + 1e-9
    assert not (ok & ~wide).any()
    idx = np.flatnonzero(ok)
    vis = ~segments_hit_boxes(np.repeat(p[None, :2], len(idx), 0), centre[idx], boxes)
    return set(cells[idx[vis]].tolist())


def test_grid_splat_covers_exactly_the_frustum_cells(site):
    cfg = GridConfig(cell_m=1.0, range_m=12.0, hfov_deg=90.0)
    origin, shape = grid_shape(site["lo"], site["hi"], cfg.cell_m)
    rng = np.random.default_rng(0)
    cams = rng.choice(len(site["cap"]), 25, replace=False)
    pos, yaw = site["cap"].poses[cams, :3], site["yaw"][cams]
    got: dict[int, set[int]] = {i: set() for i in range(len(cams))}
    for cam, cell in frustum_pairs(pos, yaw, origin, shape, cfg, site["boxes"]):
        for c, k in zip(cam.tolist(), cell.tolist()):
            got[c].add(k)
    occluded_somewhere = False
    for i in range(len(cams)):
        want = brute_force_cells(pos[i], yaw[i], origin, shape, cfg, site["boxes"])
        assert got[i] == want, f"camera {cams[i]}: {len(got[i] ^ want)} cells differ"
        assert want, "every camera of the tiny site sees some cells"
        no_occ = brute_force_cells(pos[i], yaw[i], origin, shape, cfg, np.zeros((0, 4)))
        occluded_somewhere |= len(no_occ) > len(want)
    assert occluded_somewhere, "buildings hide cells from some of these cameras"


def test_grid_cells_hold_the_mean_of_the_cameras_that_saw_them(site):
    cfg = GridConfig(cell_m=2.0, range_m=10.0)
    cap = site["cap"]
    sel = np.arange(0, len(cap), 7)
    pos, yaw, emb = cap.poses[sel, :3], site["yaw"][sel], cap.embeddings[sel]
    # fp32 storage: the means themselves (fp16 rounds them, test_baseline_precision_is_stored_and_charged).
    g = GridMap.build(pos, yaw, emb, site["lo"], site["hi"], Router(site["map"].graph), cfg, site["boxes"],
                      precision="fp32")
    origin, shape = grid_shape(site["lo"], site["hi"], cfg.cell_m)
    seen: dict[int, list[int]] = {}
    for cam, cell in frustum_pairs(pos, yaw, origin, shape, cfg, site["boxes"]):
        for c, k in zip(cam.tolist(), cell.tolist()):
            seen.setdefault(k, []).append(c)
    assert g.cells.tolist() == sorted(seen)
    for j in np.random.default_rng(1).choice(g.n_cells, 20, replace=False):
        mean = emb[seen[int(g.cells[j])]].astype(np.float64).sum(0)
        np.testing.assert_allclose(g.emb[j], mean / np.linalg.norm(mean), atol=1e-5)
        assert g.counts[j] == len(seen[int(g.cells[j])])
    # A query goes to the graph node nearest the best cell, then at most approach_m towards it.
    z = emb[3]
    res = g.query(z, site["map"].graph.poses[0])
    best = int(np.argmax(g.emb @ (z / np.linalg.norm(z))))
    node = int(Router(site["map"].graph).nearest(np.r_[g.centres[best], g.height])[0])
    assert res.goal_node == node
    assert np.linalg.norm(res.goal_pose[:2] - site["map"].graph.poses[node, :2]) <= cfg.approach_m + 1e-9
    assert res.length_m >= 0 and np.allclose(res.path[-1], res.goal_pose[:3])


def test_node_map_picks_the_brute_force_best(site):
    cap, m = site["cap"], site["map"]
    router = Router(m.graph)
    dense = NodeMap(cap.poses, cap.embeddings, router, approach_m=0.0)
    ahead = NodeMap(cap.poses, cap.embeddings, router)  # the default approach step (2 m)
    assert ahead.approach_m == 2.0
    rng = np.random.default_rng(2)
    for _ in range(10):
        z = rng.standard_normal(cap.embeddings.shape[1]).astype(np.float32)
        sims = [float(np.dot(e, z) / (np.linalg.norm(e) * np.linalg.norm(z))) for e in cap.embeddings]
        best = int(np.argmax(sims))
        res = dense.query(z, cap.poses[0])
        np.testing.assert_allclose(res.goal_pose, cap.poses[best])
        # With the approach step: 2 m on along the best pose's optical axis, same orientation and height,
        # and the route's last point is that goal.
        a = ahead.query(z, cap.poses[0])
        yaw = float(yaw_from_camera_quat(cap.poses[best, 3:]))
        np.testing.assert_allclose(a.goal_pose[:2], cap.poses[best, :2] + 2.0 * np.array([np.cos(yaw), np.sin(yaw)]))
        np.testing.assert_allclose(a.goal_pose[2:], cap.poses[best, 2:])
        np.testing.assert_allclose(a.path[-1], a.goal_pose[:3])
        np.testing.assert_allclose(a.path[:-1], res.path[:-1])  # the same route, then straight to the goal
        assert a.length_m == pytest.approx(np.linalg.norm(np.diff(a.path, axis=0), axis=1).sum())
        assert res.goal_score == pytest.approx(sims[best], abs=1e-3)  # fp16 vectors (about 3 digits)
        assert res.goal_node == int(router.nearest(cap.poses[best, :3])[0])
    # On the graph's own nodes the route ends exactly at the chosen node.
    g = m.graph
    nm = NodeMap(g.poses, cap.embeddings[g.source_index], Router(g), rows_are_nodes=True)
    z = cap.embeddings[g.source_index[5]]
    res = nm.query(z, g.poses[0])
    assert res.goal_node == int(np.argmax(nm.emb @ z)) and res.coarse_nodes[-1] == res.goal_node
    # Vectors are charged at their storage precision (fp16 by default): the stored arrays' bytes.
    assert nm.bytes_at_rest() == nm.stored_vectors().nbytes + graph_file_nbytes(g)
    assert dense.bytes_at_rest() == dense.stored_vectors().nbytes + len(cap) * 28 + graph_file_nbytes(g)


def test_baseline_precision_is_stored_and_charged(site):
    cap, m = site["cap"], site["map"]
    g = m.graph
    emb = cap.embeddings[g.source_index]
    n16 = NodeMap(g.poses, emb, Router(g), rows_are_nodes=True)
    n32 = NodeMap(g.poses, emb, Router(g), rows_are_nodes=True, precision="fp32")
    assert n16.precision == "fp16" and n16.stored_vectors().dtype == np.float16
    assert n16.nbytes() == n16.stored_vectors().nbytes == g.num_nodes * emb.shape[1] * 2
    assert n32.nbytes() == n32.stored_vectors().nbytes == g.num_nodes * emb.shape[1] * 4
    assert n32.bytes_at_rest() - n16.bytes_at_rest() == g.num_nodes * emb.shape[1] * 2
    # The answers use the stored (rounded) values: fp16 vectors are the fp32 ones rounded.
    np.testing.assert_array_equal(n16.emb, n32.emb.astype(np.float16).astype(np.float32))
    assert not np.array_equal(n16.emb, n32.emb)
    z = emb[3]
    assert n16.query(z, g.poses[0]).goal_score == pytest.approx(float(n16.emb[int(np.argmax(n16.emb @ z))] @ z
                                                                       / np.linalg.norm(z)), abs=1e-6)
    # Grid cells likewise: a vector at the storage precision and an int32 index each.
    pos, yaw = cap.poses[:, :3], site["yaw"]
    cfg = GridConfig(cell_m=4.0, range_m=15.0)
    g16 = GridMap.build(pos, yaw, cap.embeddings, site["lo"], site["hi"], Router(g), cfg, site["boxes"])
    g32 = GridMap.build(pos, yaw, cap.embeddings, site["lo"], site["hi"], Router(g), cfg, site["boxes"],
                        precision="fp32")
    d = cap.embeddings.shape[1]
    assert g16.cell_bytes() == d * 2 + 4 and g32.cell_bytes() == d * 4 + 4
    assert g16.n_cells * g16.cell_bytes() == g16.stored_vectors().nbytes + g16.n_cells * GridMap.INDEX_BYTES
    np.testing.assert_array_equal(g16.emb, g32.emb.astype(np.float16).astype(np.float32))
    with pytest.raises(Exception, match="precision"):
        NodeMap(g.poses, emb, Router(g), rows_are_nodes=True, precision="int8")


def test_node_memory_matching_is_equal_within_one_node(site):
    from lamp_core.sampling import SamplingConfig, sample_graph

    full, d = site["full"], site["cap"].embeddings.shape[1]
    rng = np.random.default_rng(3)
    scores = {"total": rng.random(full.num_nodes)}

    def bytes_of(k: int) -> int:
        g = sample_graph(full, None, SamplingConfig(method="lamp", n_nodes=k), scores=scores)
        return graph_file_nbytes(g) + k * d * 4

    target = bytes_of(150) + 700  # between two node counts
    k, got = match_node_count(bytes_of, target, full.num_nodes)
    step = bytes_of(k + 1) - got
    assert got <= target < bytes_of(k + 1)
    assert 0 <= target - got < step <= d * 4 + 400, (target, got, step)


def test_grid_memory_matching_is_equal_within_one_cell(site):
    cap, m = site["cap"], site["map"]
    d = cap.embeddings.shape[1]
    router = Router(m.graph)
    gb = graph_file_nbytes(m.graph)
    target = 300_000
    for prec in ("fp16", "fp32"):
        cfg, want = match_grid_cells(cap.poses[:, :3], site["yaw"], site["lo"], site["hi"],
                                     GridConfig(cell_m=1.0, range_m=15.0), target, gb, d, site["boxes"],
                                     precision=prec)
        g = GridMap.build(cap.poses[:, :3], site["yaw"], cap.embeddings, site["lo"], site["hi"], router, cfg,
                          site["boxes"], max_cells=want, precision=prec)
        assert g.n_cells == want
        assert 0 <= target - g.bytes_at_rest() < g.cell_bytes()
        assert cfg.cell_m > 1.0  # coarser than the finest cell tried: the budget is small
        assert want == (target - gb - 32) // GridMap.bytes_per_cell(d, prec)


def test_ram_counter_on_a_fixture():
    """RAM at query time counts every array, tensor and module weight once; the caches counter
    skips what was loaded (graph, field)."""
    import types

    import torch

    shared = np.zeros((10, 4), np.float32)  # 160 bytes, reachable twice (once through a view)
    lin = torch.nn.Linear(3, 2)  # 8 parameters, float32: 32 bytes
    graph = types.SimpleNamespace(poses=np.zeros((5, 7)))  # 280 bytes
    obj = types.SimpleNamespace(a=shared, b=[shared[:, None], {"c": np.zeros(3, np.int64)}], field=lin, graph=graph,
                                net=lin, t=torch.zeros(4, dtype=torch.float16), meta={"x": np.zeros(100)})
    assert ram_nbytes(obj) == 160 + 24 + 32 + 280 + 8
    assert resident_nbytes(obj) == 160 + 24

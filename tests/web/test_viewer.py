"""The viewer against the fake backend, without a browser: handles, GUI, live mode."""

from __future__ import annotations

import copy
import math
import urllib.request
from types import SimpleNamespace

import numpy as np
import pytest
import viser

from web_fakes import FakeBackend, MinimalBackend, loop_map, text_embedding
from lamp_core.geometry import quat_to_matrix, yaw_from_base_quat, yaw_from_camera_quat
from web import LampViewer, ViewerConfig, ViewerError, start_viewer
from web import colors as C
from web.convert import path_points, pose_from_json, pose_of, xyzw_to_wxyz

TOL = 1e-3  # m; float32 scene coordinates after recentring


def same_rotation(wxyz, q_xyzw) -> bool:
    """viser wxyz and an xyzw quaternion describe the same rotation (q ≡ -q)."""
    w = np.asarray(wxyz, dtype=np.float64)
    ref = xyzw_to_wxyz(np.asarray(q_xyzw, dtype=np.float64))
    return abs(abs(float(w @ ref)) - 1.0) < 1e-6


def world_pos(v: LampViewer, handle) -> np.ndarray:
    return v.to_world(np.asarray(handle.position, dtype=np.float64))


def seg_world(v: LampViewer, handle) -> np.ndarray:
    return v.to_world(np.asarray(handle.points, dtype=np.float64))  # [S, 2, 3]


def test_http_page_served_on_localhost(viewer):
    assert viewer.url.startswith("http://127.0.0.1:") and viewer.port > 0
    with urllib.request.urlopen(viewer.url, timeout=10) as r:
        body = r.read().decode()
    assert r.status == 200 and "<title>Viser</title>" in body


def test_share_button_hidden_and_default_host(monkeypatch, backend):
    seen = {}
    orig = viser.ViserServer.__init__
    orig_theme = viser._gui_api.GuiApi.configure_theme

    def spy_init(self, host="0.0.0.0", port=8080, **kw):
        seen["host"] = host
        orig(self, host=host, port=port, **kw)

    def spy_theme(self, **kw):
        seen.update(kw)
        return orig_theme(self, **kw)

    monkeypatch.setattr(viser.ViserServer, "__init__", spy_init)
    monkeypatch.setattr(viser._gui_api.GuiApi, "configure_theme", spy_theme)
    v = start_viewer(backend, port=0)
    try:
        assert seen["host"] == "127.0.0.1"
        assert seen["show_share_button"] is False
    finally:
        v.stop()


def test_level_drawn_recentred(viewer, backend):
    m = backend.get_map("campus", "L1")
    assert (viewer.site_id, viewer.level) == ("campus", "L1")
    nodes = viewer.handle("nodes")
    assert nodes.precision == "float32"
    pts = np.asarray(nodes.points, dtype=np.float64)
    assert np.abs(pts).max() < 30  # recentred: the site lies 5 km from the world origin
    np.testing.assert_allclose(viewer.to_world(pts), m.graph.poses[:, :3], atol=TOL)
    np.testing.assert_array_equal(nodes.colors, np.tile(C.NODE_COLOR, (len(pts), 1)))
    trav = viewer.handle("traversal")
    assert len(trav.points) == len(m.traversal) and trav.point_size < nodes.point_size
    # Edges come from the polylines (2 segments each), not straight node-to-node lines.
    edges = seg_world(viewer, viewer.handle("edges"))
    assert edges.shape == (2 * len(m.graph.edges), 2, 3)
    np.testing.assert_allclose(edges[0, 1], m.graph.polylines[0][1], atol=TOL)
    # Start defaults to the first node's pose.
    start = viewer.handle("start")
    np.testing.assert_allclose(world_pos(viewer, start), m.graph.poses[0, :3], atol=TOL)
    assert same_rotation(start.wxyz, m.graph.poses[0, 3:])
    assert "Simulated site" in viewer.gui["map_info"].content


def test_toggles_hide_traversal_edges_heatmap(viewer):
    viewer.gui["traversal_show"].value = False
    viewer.gui["edges_show"].value = False
    assert viewer.handle("traversal").visible is False and viewer.handle("edges").visible is False
    viewer.gui["traversal_show"].value = True
    assert viewer.handle("traversal").visible is True
    viewer.run_query("a blue door")
    viewer.gui["heatmap_show"].value = False
    assert viewer.handle("heatmap").visible is False


def test_query_draws_response(viewer, backend):
    m = backend.get_map("campus", "L1")
    resp = viewer.run_query("red fire extinguisher")
    req = backend.requests[-1]
    assert req["goal"] == {"text": "red fire extinguisher"}
    assert req["site_id"] == "campus" and req["start"]["level_name"] == "L1"
    assert req["options"]["top_k"] == 5
    # The start is sent as a base_link orientation with the start camera's heading.
    q_req = pose_from_json(req["start"]["pose"])[3:]
    start = viewer.handle("start")
    yaw_cam = float(yaw_from_camera_quat(np.asarray(start.wxyz)[[1, 2, 3, 0]]))
    assert math.isclose(float(yaw_from_base_quat(q_req)), yaw_cam, abs_tol=1e-6)
    np.testing.assert_allclose(quat_to_matrix(q_req)[:, 2], [0, 0, 1], atol=1e-9)  # z up

    # Node colours are ordered like the similarities (viridis: green rises with the value).
    sims = np.asarray(resp["node_scores"])
    cols = np.asarray(viewer.handle("nodes").colors)
    green = cols[np.argsort(sims), 1].astype(int)
    assert np.all(np.diff(green) >= 0) and green[-1] - green[0] > 150
    t, dist = C.viridis_scalar(cols)
    assert np.all(dist < 1e-9)
    assert np.corrcoef(t, sims)[0, 1] > 0.99

    # Paths at the returned positions.
    coarse, fine = path_points(resp)
    cp = seg_world(viewer, viewer.handle("coarse_path"))
    assert cp.shape == (len(coarse) - 1, 2, 3)
    np.testing.assert_allclose(cp[:, 0], coarse[:-1], atol=TOL)
    np.testing.assert_allclose(cp[-1, 1], coarse[-1], atol=TOL)
    fp = seg_world(viewer, viewer.handle("fine_path"))
    np.testing.assert_allclose(fp[:, 0], fine[:-1], atol=TOL)
    assert tuple(np.asarray(viewer.handle("coarse_path").colors).reshape(-1)[:3]) == C.COARSE_PATH_COLOR

    # Goal frustum at the refined goal pose, wxyz = the response's xyzw reordered.
    goal = pose_of(resp["goal"])
    g = viewer.handle("goal")
    np.testing.assert_allclose(world_pos(viewer, g), goal[:3], atol=TOL)
    np.testing.assert_allclose(np.asarray(g.wxyz), xyzw_to_wxyz(goal[3:]), atol=1e-6)

    # Candidates: labels with scores at the candidates' positions.
    assert len(resp["candidates"]) == 5
    for i, cand in enumerate(resp["candidates"]):
        lab = viewer.handle(f"candidate_labels/{i}")
        assert f"#{i + 1} {cand['score']:.3f}" in lab.text
        np.testing.assert_allclose(world_pos(viewer, viewer.handle(f"candidates/{i}")),
                                   pose_of(cand)[:3], atol=TOL)
    # κ and score in the GUI; legend gives the range.
    assert "κ 42.5" in viewer.gui["result"].content
    lo, hi = viewer.color_range
    assert f"{hi:.3f}" in viewer.gui["legend"].content and lo <= sims.min() and hi >= sims.max()
    assert viewer.gui["colorbar"].visible


def test_heatmap_size_position_and_colours(viewer, backend):
    viewer.run_query("a bench")
    site, level, text, height, res = backend.heatmap_calls[-1]
    assert (site, level, text) == ("campus", "L1", "a bench")
    assert height == pytest.approx(viewer.gui["heatmap_height"].value)
    assert res == pytest.approx(viewer.gui["heatmap_resolution"].value)
    hm = backend.heatmap(site, level, text, height, res)
    H, W = hm.sims.shape
    h = viewer.handle("heatmap")
    img = np.asarray(h.image)
    up = img.shape[0] // H
    assert up >= 2 and img.shape == (H * up, W * up, 4)
    assert img.shape[0] <= viewer.config.heatmap_max_image_side
    assert h.render_width == pytest.approx(W * res) and h.render_height == pytest.approx(H * res)
    # Centred on the grid; drawn a little below its height so nodes and paths stay visible.
    drop = height - world_pos(viewer, h)[2]
    assert 0 < drop <= max(0.05, viewer.extent / 400) + TOL
    np.testing.assert_allclose(world_pos(viewer, h)[:2],
                               [(hm.xs[0] + hm.xs[-1]) / 2, (hm.ys[0] + hm.ys[-1]) / 2], atol=TOL)
    # Row i of the image is ys[i] (image rows run along +y); colours follow the sims.
    lo, hi = viewer.color_range
    np.testing.assert_array_equal(img[::up, ::up, :3], C.viridis(hm.sims, lo, hi))
    # The slider recomputes it at the new height and resolution.
    n = len(backend.heatmap_calls)
    viewer.gui["heatmap_resolution"].value = 2.0
    assert len(backend.heatmap_calls) == n + 1 and backend.heatmap_calls[-1][4] == pytest.approx(2.0)
    h2 = viewer.handle("heatmap")
    assert np.asarray(h2.image).shape[0] < img.shape[0] * 2.0 / 0.4 and h2.render_width > 0
    n = len(backend.heatmap_calls)
    viewer.update_heatmap(height=2.0)
    assert len(backend.heatmap_calls) == n + 1 and backend.heatmap_calls[-1][3] == pytest.approx(2.0)
    assert world_pos(viewer, viewer.handle("heatmap"))[2] == pytest.approx(2.0 - drop, abs=TOL)


def test_stale_heatmap_dropped(viewer, backend):
    viewer.run_query("a bench", heatmap=False)
    assert "heatmap" not in viewer.drawn
    orig = backend.heatmap

    def slow_heatmap(*a):
        viewer.select("campus", "L2")  # the operator switched level while it was computed
        return orig(*a)

    backend.heatmap = slow_heatmap
    assert viewer.update_heatmap() is None
    assert viewer.level == "L2" and "heatmap" not in viewer.drawn and viewer.heatmap is None


def test_heatmap_capped_to_max_cells(backend):
    v = start_viewer(backend, port=0, config=ViewerConfig(heatmap_max_cells=400))
    try:
        v.gui["heatmap_resolution"].value = v.gui["heatmap_resolution"].min
        v.run_query("a lamp")
        res = backend.heatmap_calls[-1][4]
        lo, hi = backend.get_map("campus", "L1").bounds()
        assert res >= math.sqrt(np.prod(hi[:2] - lo[:2]) / 400) - 1e-9  # raised before asking
        assert v.heatmap["sims"].size <= 400
    finally:
        v.stop()


def test_gui_search_button(viewer, backend):
    viewer.gui["text"].value = "a green plant"
    viewer.gui["top_k"].value = 3
    viewer.gui["search"].value = True  # fires on_click
    assert backend.requests[-1]["goal"]["text"] == "a green plant"
    assert backend.requests[-1]["options"]["top_k"] == 3
    assert "candidates/2" in viewer.drawn and "candidates/3" not in viewer.drawn
    assert viewer.gui["search"].disabled is False
    assert "Answered" in viewer.gui["status"].content and "heatmap in" in viewer.gui["status"].content
    assert "heatmap" in viewer.drawn and backend.heatmap_calls[-1][2] == "a green plant"


def test_gui_errors_shown_not_raised(viewer, backend):
    viewer.gui["text"].value = "   "
    viewer.gui["search"].value = True
    assert "BAD_GOAL" in viewer.gui["status"].content and not backend.requests
    with pytest.raises(ViewerError, match="type a goal"):
        viewer.run_query("")

    def fail(request):
        from lamp_core.errors import QueryError
        raise QueryError("no route from the start to the goal", code="NO_VALID_ROUTE")

    backend.query = fail
    viewer.gui["text"].value = "a chair"
    viewer.gui["search"].value = True
    assert "NO_VALID_ROUTE" in viewer.gui["status"].content


def test_response_not_mutated(viewer, backend):
    seen = []
    orig = backend.query

    def query(request):
        r = orig(request)
        seen.append((copy.deepcopy(request), copy.deepcopy(r), r))
        return r

    backend.query = query
    out = viewer.run_query("a red car")
    req0, resp0, resp = seen[-1]
    assert out is resp and out == resp0 and backend.requests[-1] == req0


def test_select_site_and_level(viewer, backend):
    viewer.run_query("a desk")
    viewer.select("campus", "L2")
    m2 = backend.get_map("campus", "L2")
    assert viewer.gui["level"].value == "L2"
    assert "goal" not in viewer.drawn and "heatmap" not in viewer.drawn  # old query cleared
    np.testing.assert_allclose(viewer.to_world(np.asarray(viewer.handle("nodes").points)),
                               m2.graph.poses[:, :3], atol=TOL)
    assert viewer.scene_origin[2] == pytest.approx(4.0)  # the level's elevation
    # Dropdowns drive the selection too.
    viewer.gui["site"].value = "depot"
    assert (viewer.site_id, viewer.level) == ("depot", "B1")
    assert viewer.gui["level"].options == ("B1",)
    viewer.gui["site"].value = "campus"
    viewer.gui["level"].value = "L2"
    assert (viewer.site_id, viewer.level) == ("campus", "L2")
    with pytest.raises(ViewerError, match="unknown site 'nowhere'"):
        viewer.select("nowhere", "L1")
    with pytest.raises(ViewerError, match="no level 'L9'"):
        viewer.select("campus", "L9")
    # A query on L2 is sent for L2.
    viewer.run_query("a desk")
    assert backend.requests[-1]["start"]["level_name"] == "L2"


def test_click_sets_start_on_ground_plane(viewer, backend):
    m = backend.get_map("campus", "L1")
    z_plane = float(np.median(m.graph.poses[:, 2]))
    target_world = np.array([5003.0, -2995.0, z_plane])
    origin = viewer.to_scene(target_world) + np.array([-4.0, 0.0, 8.0])
    direction = (viewer.to_scene(target_world) - origin)
    direction /= np.linalg.norm(direction)
    viewer.gui["start_yaw"].value = 90.0
    ev = SimpleNamespace(ray_origin=tuple(origin), ray_direction=tuple(direction), client=None)
    viewer._on_scene_click(ev)  # what viser calls on a click in the scene
    np.testing.assert_allclose(viewer.start_pose[:3], target_world, atol=1e-6)
    assert math.isclose(float(yaw_from_camera_quat(viewer.start_pose[3:])), math.pi / 2, abs_tol=1e-6)
    np.testing.assert_allclose(world_pos(viewer, viewer.handle("start")), target_world, atol=TOL)
    viewer.run_query("a tree")
    sent = pose_from_json(backend.requests[-1]["start"]["pose"])
    np.testing.assert_allclose(sent[:3], target_world, atol=1e-9)
    # A ray that misses the plane leaves the start and says so.
    viewer._on_scene_click(SimpleNamespace(ray_origin=(0, 0, 50.0), ray_direction=(0, 0, 1.0), client=None))
    np.testing.assert_allclose(viewer.start_pose[:3], target_world, atol=1e-6)
    assert "does not hit" in viewer.gui["status"].content


def test_node_similarities_from_optional_method(backend):
    backend.node_scores_in_response = False
    v = start_viewer(backend, port=0)
    try:
        v.run_query("a fountain")
        expected = backend.get_map("campus", "L1").mu @ text_embedding("a fountain")
        np.testing.assert_allclose(v.node_similarities, expected)
    finally:
        v.stop()


def test_minimal_backend_without_extras(backend):
    backend.node_scores_in_response = False
    v = start_viewer(MinimalBackend(backend), port=0)
    try:
        # Without traversal_points the viewer falls back to LampMap.traversal.
        assert len(v.handle("traversal").points) == len(backend.get_map("campus", "L1").traversal)
        resp = v.run_query("a fountain")
        assert "goal" in v.drawn and "heatmap" not in v.drawn
        np.testing.assert_array_equal(v.handle("nodes").colors,
                                      np.tile(C.NODE_COLOR, (len(v.handle("nodes").points), 1)))
        assert "No per-node similarities" in v.gui["legend"].content
        assert "no heatmap" in v.gui["heatmap_info"].content
        assert resp["goal"]["kappa"] == 42.5
    finally:
        v.stop()


def test_no_traversal_disables_toggle():
    m = loop_map()
    m.traversal = None
    v = start_viewer(MinimalBackend(FakeBackend([m])), port=0)
    try:
        assert "traversal" not in v.drawn and v.gui["traversal_show"].disabled
    finally:
        v.stop()


def test_live_mode_draws_published_queries(viewer, backend):
    assert viewer.live and backend.subscriber_count == 1
    req = {"site_id": "campus", "goal": {"text": "the loading dock"},
           "start": {"level_name": "L1", "pose": {"position": {"x": 5020.0, "y": -3000.0, "z": 1.2},
                                                  "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}},
           "options": {"top_k": 2}}
    resp = backend.answer(req)
    frozen = copy.deepcopy(resp)
    backend.publish(req, resp)  # as if fleet software had POSTed it
    assert viewer.wait_live(5.0)
    assert resp == frozen  # the viewer never changes the answer
    g = viewer.handle("live/0/goal")
    goal = pose_of(resp["goal"])
    np.testing.assert_allclose(world_pos(viewer, g), goal[:3], atol=TOL)
    assert same_rotation(g.wxyz, goal[3:])
    coarse, _ = path_points(resp)
    np.testing.assert_allclose(seg_world(viewer, viewer.handle("live/0/coarse_path"))[:, 0], coarse[:-1], atol=TOL)
    assert "the loading dock" in viewer.handle("live/0/label").text
    assert "the loading dock" in viewer.gui["live_info"].content
    # The viewer's own query does not show up as a live one.
    viewer.run_query("a bench")
    assert viewer.wait_live(5.0)
    assert len(viewer.live_queries) == 1


def test_live_keeps_latest_in_distinct_colours(backend):
    v = start_viewer(backend, port=0, config=ViewerConfig(live_keep=3))
    try:
        texts = [f"query {i}" for i in range(5)]
        for i, t in enumerate(texts):
            req = {"site_id": "campus", "goal": {"text": t},
                   "start": {"level_name": "L1",
                             "pose": {"position": {"x": 5000.0 + i, "y": -3019.0, "z": 1.2},
                                      "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}}
            backend.publish(req, backend.answer(req))
        assert v.wait_live(5.0)
        assert [e["request"]["goal"]["text"] for e in v.live_queries] == ["query 4", "query 3", "query 2"]
        goals = sorted(k for k in v.drawn if k.startswith("live/") and k.endswith("/goal"))
        assert goals == ["live/0/goal", "live/1/goal", "live/2/goal"]
        cols = {tuple(np.asarray(v.handle(k).color).tolist()) for k in goals}
        assert len(cols) == 3
        # A query on another level is listed but not drawn here.
        req = {"site_id": "campus", "goal": {"text": "upstairs"},
               "start": {"level_name": "L2", "pose": {"position": {"x": 5015.0, "y": -3000.0, "z": 5.2},
                                                      "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}}
        backend.publish(req, backend.answer(req))
        assert v.wait_live(5.0)
        assert "live/0/goal" not in v.drawn and "other level" in v.gui["live_info"].content
        # Toggling live mode off unsubscribes and clears.
        v.gui["live"].value = False
        assert backend.subscriber_count == 0 and not any(k.startswith("live/") for k in v.drawn)
        backend.publish(req, backend.answer(req))
        assert v.wait_live(1.0) and not v.live_queries
        v.gui["live"].value = True
        assert backend.subscriber_count == 1
    finally:
        v.stop()
    assert backend.subscriber_count == 0


def test_live_callback_never_raises(viewer, backend):
    backend.publish({"site_id": "campus"}, {"goal": {"pose": "garbage"}})
    backend.publish({}, None)
    assert viewer.wait_live(5.0)
    assert not any(k.startswith("live/") for k in viewer.drawn)


def test_map_replaced_is_redrawn(viewer, backend):
    backend.maps[("campus", "L1")] = loop_map("campus", "L1", n=25, seed=5)
    viewer.run_query("a sign")
    assert len(viewer.handle("nodes").points) == 25
    assert len(viewer.handle("nodes").colors) == 25


def test_refresh_sites_redraws_replaced_level(viewer, backend):
    nodes = viewer.handle("nodes")
    viewer.refresh_sites()  # nothing changed: nothing redrawn
    assert viewer.handle("nodes") is nodes
    backend.maps[("campus", "L1")] = loop_map("campus", "L1", n=33, seed=7)
    viewer.refresh_sites()  # what the service calls when the registry changes
    assert len(viewer.handle("nodes").points) == 33
    del backend.maps[("campus", "L1")]
    viewer.refresh_sites()  # the shown level is gone: the first remaining one is shown
    assert (viewer.site_id, viewer.level) == ("campus", "L2")


def test_no_sites(backend):
    empty = FakeBackend([])
    v = start_viewer(empty, port=0)
    try:
        assert v.site_id is None and "No maps are loaded" in v.gui["status"].content
        with pytest.raises(ViewerError):
            v.run_query("anything")
        empty.maps = backend.maps
        v.gui["reload"].value = True
        assert (v.site_id, v.level) == ("campus", "L1") and "nodes" in v.drawn
    finally:
        v.stop()


def test_stop_frees_port(backend):
    v = start_viewer(backend, port=0)
    url = v.url
    v.stop()
    v.stop()  # idempotent
    with pytest.raises(OSError):
        urllib.request.urlopen(url, timeout=2)

"""The viewer against the fake backend, without a browser: a headless websocket client per
"browser" gives real viser client handles; assertions are on each session's handles."""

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
from web import ViewerConfig, ViewerError, start_viewer
from web import colors as C
from web.convert import camera_pose_of, path_points, pose_from_json, xyzw_to_wxyz

TOL = 1e-3  # m; float32 scene coordinates after recentring


def same_rotation(wxyz, q_xyzw) -> bool:
    """viser wxyz and an xyzw quaternion describe the same rotation (q ≡ -q)."""
    w = np.asarray(wxyz, dtype=np.float64)
    ref = xyzw_to_wxyz(np.asarray(q_xyzw, dtype=np.float64))
    return abs(abs(float(w @ ref)) - 1.0) < 1e-6


def world_pos(s, handle) -> np.ndarray:
    return s.frame.to_world(np.asarray(handle.position, dtype=np.float64))


def seg_world(s, handle, lift: bool = False) -> np.ndarray:
    p = s.frame.to_world(np.asarray(handle.points, dtype=np.float64))  # [S, 2, 3]
    return p - np.array([0.0, 0.0, s.frame.lift]) if lift else p


def fleet_request(text, level="L1", x=5020.0, client_id=None):
    req = {"site_id": "campus", "goal": {"text": text},
           "start": {"level_name": level, "pose": {"position": {"x": x, "y": -3000.0, "z": 1.2},
                                                   "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}},
           "options": {"top_k": 2}}
    if client_id:
        req["client_id"] = client_id
    return req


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


def test_level_drawn_recentred_with_the_traversed_area_as_floor(session, backend):
    s = session
    m = backend.get_map("campus", "L1")
    assert (s.site_id, s.level) == ("campus", "L1")
    nodes = s.layers.level.nodes
    assert nodes.precision == "float32"
    pts = np.asarray(nodes.points, dtype=np.float64)
    assert np.abs(pts).max() < 30  # recentred: the site lies 5 km from the world origin
    np.testing.assert_allclose(s.frame.to_world(pts), m.graph.poses[:, :3], atol=TOL)
    np.testing.assert_array_equal(nodes.colors, np.tile(C.NODE_COLOR, (len(pts), 1)))
    trav = s.layers.level.traversal
    assert len(trav.points) == len(m.traversal) and trav.point_size < nodes.point_size
    edges = seg_world(s, s.layers.level.edges)  # from the polylines (2 segments each)
    assert edges.shape == (2 * len(m.graph.edges), 2, 3)
    np.testing.assert_allclose(edges[0, 1], m.graph.polylines[0][1], atol=TOL)
    start = s.layers.query.start
    np.testing.assert_allclose(world_pos(s, start), m.graph.poses[0, :3], atol=TOL)
    assert same_rotation(start.wxyz, m.graph.poses[0, 3:])
    assert "Simulated site" in s.map_panel.info.content and "no floor plan" in s.map_panel.info.content
    # No floor plan: the traversed area is the ground plane, under everything.
    floor = s.layers.floor
    assert floor.kind == "traversed area" and floor.plane is not None
    assert world_pos(s, floor.plane)[2] < m.elevation
    img = floor.image
    drawn = (img == C.TRAVERSED_AREA_COLOR).all(-1)
    assert 0.05 < drawn.mean() < 0.9  # a band around the loop, not the whole square
    assert ((img == C.FLOOR_UNKNOWN_COLOR).all(-1) | drawn).all()


def test_toggles_hide_floor_traversal_edges_heatmap(session):
    s = session
    s.map_panel.traversal_show.value = False
    s.map_panel.edges_show.value = False
    s.map_panel.floor_show.value = False
    lv = s.layers.level
    assert lv.traversal.visible is False and lv.edges.visible is False and s.layers.floor.plane.visible is False
    s.map_panel.traversal_show.value = True
    assert lv.traversal.visible is True
    s.run_query("a blue door")
    s.heatmap_panel.show.value = False
    assert s.layers.heatmap.image.visible is False


def test_query_draws_response_with_only_the_goal_labelled(session, backend):
    s = session
    resp = s.run_query("red fire extinguisher")
    req = backend.requests[-1]
    assert req["goal"] == {"text": "red fire extinguisher"}
    assert req["site_id"] == "campus" and req["start"]["level_name"] == "L1"
    assert req["options"]["top_k"] == 5
    q_req = pose_from_json(req["start"]["pose"])[3:]  # base_link with the start camera's heading
    yaw_cam = float(yaw_from_camera_quat(np.asarray(s.layers.query.start.wxyz)[[1, 2, 3, 0]]))
    assert math.isclose(float(yaw_from_base_quat(q_req)), yaw_cam, abs_tol=1e-6)
    np.testing.assert_allclose(quat_to_matrix(q_req)[:, 2], [0, 0, 1], atol=1e-9)

    sims = np.asarray(resp["node_scores"])  # node colours ordered like the similarities
    cols = np.asarray(s.layers.level.nodes.colors)
    green = cols[np.argsort(sims), 1].astype(int)
    assert np.all(np.diff(green) >= 0) and green[-1] - green[0] > 150

    q = s.layers.query
    coarse, fine = path_points(resp)
    cp = seg_world(s, q.coarse, lift=True)
    assert cp.shape == (len(coarse) - 1, 2, 3)
    np.testing.assert_allclose(cp[:, 0], coarse[:-1], atol=TOL)
    np.testing.assert_allclose(seg_world(s, q.fine, lift=True)[:, 0], fine[:-1], atol=TOL)
    assert tuple(np.asarray(q.coarse.colors).reshape(-1)[:3]) == C.COARSE_PATH_COLOR

    goal = camera_pose_of(resp["goal"])
    np.testing.assert_allclose(world_pos(s, q.goal), goal[:3], atol=TOL)
    np.testing.assert_allclose(np.asarray(q.goal.wxyz), xyzw_to_wxyz(goal[3:]), atol=1e-6)
    # The goal is the one text label; candidates are small numbered markers, no scores.
    assert "red fire extinguisher" in q.goal_label.text and "κ 42" in q.goal_label.text
    assert len(q.candidates) == 5
    for i, cand in enumerate(resp["candidates"]):
        np.testing.assert_allclose(world_pos(s, q.candidates[i]), camera_pose_of(cand)[:3], atol=TOL)
    assert all(lab.text.isdigit() for lab in q.candidate_numbers)
    g_xy = goal[:2]
    near_goal = [i for i, c in enumerate(resp["candidates"])
                 if np.linalg.norm(camera_pose_of(c)[:2] - g_xy) < 0.6 * s.frame.marker]
    assert len(q.candidate_numbers) == 5 - len(near_goal)
    assert "κ 42.5" in s.query_panel.result.content
    lo, hi = s.color_range
    assert f"{hi:.3f}" in s.query_panel.legend.content and s.query_panel.colorbar.visible


def test_candidate_details_on_click(session):
    s = session
    resp = s.run_query("a bench", heatmap=False)
    q = s.layers.query
    s._on_candidate_click(2)  # what the marker's on_click calls
    c = resp["candidates"][2]
    assert f"{c['score']:.3f}" in s.query_panel.candidate_info.content and "#3" in s.query_panel.candidate_info.content
    assert tuple(np.asarray(q.candidates[2].color).tolist()) == C.SELECTED_COLOR
    assert tuple(np.asarray(q.candidates[0].color).tolist()) == C.CANDIDATE_COLOR
    s.query_panel.candidate.value = s.query_panel.candidate.options[0]  # the dropdown does the same
    assert "#1" in s.query_panel.candidate_info.content and s.selected_candidate == 0


def test_camera_fits_start_route_and_goal_after_a_search_and_top_down(session):
    s = session
    resp = s.run_query("a desk", heatmap=False)
    pos, look = (np.asarray(v) for v in s.camera_target)
    np.testing.assert_allclose(s.client.camera.look_at, look, atol=1e-6)
    pts = s.frame.to_scene(s.result_points(resp))
    fov, aspect = s._camera_fov_aspect()
    # Every result point is inside the camera's view cone.
    axis = (look - pos) / np.linalg.norm(look - pos)
    rel = pts - pos
    ang = np.arccos(np.clip((rel @ axis) / np.linalg.norm(rel, axis=1), -1, 1))
    assert np.all(ang < fov / 2)
    assert pos[2] > look[2]  # from above
    s.view_top_down()
    pos, look = (np.asarray(v) for v in s.camera_target)
    d = (look - pos) / np.linalg.norm(look - pos)
    assert d[2] < -0.999  # straight down
    s.map_panel.fit.value = True  # the button
    assert not np.allclose(s.camera_target[0], pos)


def cell_samples(s):
    """One texture pixel per heatmap cell ``[H, W, 3]`` and the floor colour under it ``[H, W, 3]``."""
    hm, layer = s.heatmap, s.layers.heatmap
    u = layer.upsample
    img = np.asarray(layer.image.image)
    xs, ys = hm["xs"], hm["ys"]
    dx, dy = xs[1] - xs[0], ys[1] - ys[0]
    k = u // 2
    px = xs[0] - dx / 2 + (np.arange(len(xs)) * u + k + 0.5) * dx / u
    py = ys[0] - dy / 2 + (np.arange(len(ys)) * u + k + 0.5) * dy / u
    X, Y = np.meshgrid(px, py)
    floor = s.layers.floor.colors_at(np.stack([X.ravel(), Y.ravel()], 1)).reshape(X.shape + (3,))
    return img[k::u, k::u], floor


def test_heatmap_only_over_visited_space_with_adjustable_opacity(session, backend):
    s = session
    s.heatmap_panel.opacity.value = 1.0
    s.run_query("a bench")
    site, level, text, height, res = backend.heatmap_calls[-1]
    assert (site, level, text) == ("campus", "L1", "a bench")
    assert height == pytest.approx(s.heatmap_panel.height.value)
    hm = backend.heatmap(site, level, text, height, res)
    H, W = hm.sims.shape
    h = s.layers.heatmap.image
    img = np.asarray(h.image)
    up = s.layers.heatmap.upsample
    assert up >= 2 and img.shape == (H * up, W * up, 3)  # opaque: it carries the floor's colours
    assert h.render_width == pytest.approx(W * res) and h.render_height == pytest.approx(H * res)
    np.testing.assert_allclose(world_pos(s, h)[:2], [(hm.xs[0] + hm.xs[-1]) / 2, (hm.ys[0] + hm.ys[-1]) / 2],
                               atol=TOL)
    # Drawn between the floor and the routes.
    assert world_pos(s, s.layers.floor.plane)[2] < world_pos(s, h)[2] < s.frame.origin[2]
    # Viridis exactly on cells near the traversal (no floor plan here), the floor elsewhere.
    from scipy.spatial import cKDTree

    X, Y = np.meshgrid(hm.xs, hm.ys)
    d, _ = cKDTree(s.visited_xy).query(np.stack([X.ravel(), Y.ravel()], 1))
    near = (d <= s.visit_radius()).reshape(H, W)
    np.testing.assert_array_equal(s.heatmap["mask"], near)
    assert 0.1 < near.mean() < 0.9
    lo, hi = s.color_range  # the colour range is over the drawn cells only
    cells, floor = cell_samples(s)
    np.testing.assert_array_equal(cells[near], C.viridis(hm.sims[near], lo, hi))
    np.testing.assert_array_equal(cells[~near], floor[~near])
    # Opacity slider: the same cells blend with the floor; no new field evaluation.
    n = len(backend.heatmap_calls)
    s.heatmap_panel.opacity.value = 0.4
    cells, floor = cell_samples(s)
    blend = (0.4 * C.viridis(hm.sims, lo, hi).astype(float) + 0.6 * floor.astype(float)).round()
    assert len(backend.heatmap_calls) == n
    np.testing.assert_array_equal(cells[near], blend[near])
    np.testing.assert_array_equal(cells[~near], floor[~near])
    # "all" draws the bounding box.
    s.heatmap_panel.mask.value = "all"
    assert s.heatmap["mask"].all()
    cells, floor = cell_samples(s)
    np.testing.assert_array_equal(cells, blend)
    # The cell-size slider recomputes it.
    s.heatmap_panel.resolution.value = 2.0
    assert len(backend.heatmap_calls) == n + 1 and backend.heatmap_calls[-1][4] == pytest.approx(2.0)


def test_stale_heatmap_dropped(session, backend):
    s = session
    s.run_query("a bench", heatmap=False)
    assert s.layers.heatmap.image is None
    orig = backend.heatmap

    def slow_heatmap(*a):
        s.select("campus", "L2")  # the operator switched level while it was computed
        return orig(*a)

    backend.heatmap = slow_heatmap
    assert s.update_heatmap() is None
    assert s.level == "L2" and s.layers.heatmap.image is None and s.heatmap is None


def test_heatmap_capped_to_max_cells(backend, connect):
    v = start_viewer(backend, port=0, config=ViewerConfig(heatmap_max_cells=400))
    try:
        s = connect(v)
        s.heatmap_panel.resolution.value = s.heatmap_panel.resolution.min
        s.run_query("a lamp")
        res = backend.heatmap_calls[-1][4]
        lo, hi = backend.get_map("campus", "L1").bounds()
        assert res >= math.sqrt(np.prod(hi[:2] - lo[:2]) / 400) - 1e-9
        assert s.heatmap["sims"].size <= 400
    finally:
        v.stop()


def test_gui_search_button(session, backend):
    s = session
    s.query_panel.text.value = "a green plant"
    s.query_panel.top_k.value = 3
    s.query_panel.search.value = True  # fires on_click
    assert backend.requests[-1]["goal"]["text"] == "a green plant"
    assert backend.requests[-1]["options"]["top_k"] == 3
    assert len(s.layers.query.candidates) == 3
    assert s.query_panel.search.disabled is False
    assert "Answered" in s.status.status.content and "heatmap in" in s.status.status.content
    assert s.layers.heatmap.image is not None and backend.heatmap_calls[-1][2] == "a green plant"


def test_gui_errors_shown_not_raised(session, backend):
    s = session
    s.query_panel.text.value = "   "
    s.query_panel.search.value = True
    assert "BAD_GOAL" in s.status.status.content and not backend.requests
    with pytest.raises(ViewerError, match="type a goal"):
        s.run_query("")

    def fail(request):
        from lamp_core.errors import QueryError
        raise QueryError("no route from the start to the goal", code="NO_VALID_ROUTE")

    backend.query = fail
    s.query_panel.text.value = "a chair"
    s.query_panel.search.value = True
    assert "NO_VALID_ROUTE" in s.status.status.content
    s.map_panel.fit.value = True  # nothing to fit yet: said, not raised
    assert "NO_RESULT" in s.status.status.content


def test_response_not_mutated(session, backend):
    seen = []
    orig = backend.query

    def query(request):
        r = orig(request)
        seen.append((copy.deepcopy(request), copy.deepcopy(r), r))
        return r

    backend.query = query
    out = session.run_query("a red car")
    req0, resp0, resp = seen[-1]
    assert out is resp and out == resp0 and backend.requests[-1] == req0


def test_select_site_and_level(session, backend):
    s = session
    s.run_query("a desk")
    s.select("campus", "L2")
    m2 = backend.get_map("campus", "L2")
    assert s.map_panel.level.value == "L2"
    assert s.layers.query.goal is None and s.layers.heatmap.image is None  # old query cleared
    np.testing.assert_allclose(s.frame.to_world(np.asarray(s.layers.level.nodes.points)), m2.graph.poses[:, :3],
                               atol=TOL)
    assert s.frame.origin[2] == pytest.approx(4.0)  # the level's elevation
    s.map_panel.site.value = "depot"
    assert (s.site_id, s.level) == ("depot", "B1") and s.map_panel.level.options == ("B1",)
    s.map_panel.site.value = "campus"
    s.map_panel.level.value = "L2"
    assert (s.site_id, s.level) == ("campus", "L2")
    with pytest.raises(ViewerError, match="unknown site 'nowhere'"):
        s.select("nowhere", "L1")
    with pytest.raises(ViewerError, match="no level 'L9'"):
        s.select("campus", "L9")
    s.run_query("a desk")
    assert backend.requests[-1]["start"]["level_name"] == "L2"


def test_click_sets_start_on_ground_plane(session, backend):
    s = session
    m = backend.get_map("campus", "L1")
    z_plane = float(np.median(m.graph.poses[:, 2]))
    target_world = np.array([5003.0, -2995.0, z_plane])
    origin = s.frame.to_scene(target_world) + np.array([-4.0, 0.0, 8.0])
    direction = s.frame.to_scene(target_world) - origin
    direction /= np.linalg.norm(direction)
    s.query_panel.start_yaw.value = 90.0
    s.on_scene_click(SimpleNamespace(ray_origin=tuple(origin), ray_direction=tuple(direction), client=None))
    np.testing.assert_allclose(s.start_pose[:3], target_world, atol=1e-6)
    assert math.isclose(float(yaw_from_camera_quat(s.start_pose[3:])), math.pi / 2, abs_tol=1e-6)
    np.testing.assert_allclose(world_pos(s, s.layers.query.start), target_world, atol=TOL)
    s.run_query("a tree")
    np.testing.assert_allclose(pose_from_json(backend.requests[-1]["start"]["pose"])[:3], target_world, atol=1e-9)
    s.on_scene_click(SimpleNamespace(ray_origin=(0, 0, 50.0), ray_direction=(0, 0, 1.0), client=None))
    np.testing.assert_allclose(s.start_pose[:3], target_world, atol=1e-6)
    assert "does not hit" in s.status.status.content


def test_node_similarities_from_optional_method(backend, connect):
    backend.node_scores_in_response = False
    v = start_viewer(backend, port=0)
    try:
        s = connect(v)
        s.run_query("a fountain")
        np.testing.assert_allclose(s.node_similarities, backend.get_map("campus", "L1").mu @ text_embedding("a fountain"))
    finally:
        v.stop()


def test_minimal_backend_without_extras(backend, connect):
    backend.node_scores_in_response = False
    v = start_viewer(MinimalBackend(backend), port=0)
    try:
        s = connect(v)
        assert len(s.layers.level.traversal.points) == len(backend.get_map("campus", "L1").traversal)
        resp = s.run_query("a fountain")
        assert s.layers.query.goal is not None and s.layers.heatmap.image is None
        np.testing.assert_array_equal(s.layers.level.nodes.colors,
                                      np.tile(C.NODE_COLOR, (len(s.layers.level.nodes.points), 1)))
        assert "No per-node similarities" in s.query_panel.legend.content
        assert "no heatmap" in s.heatmap_panel.info.content
        assert resp["goal"]["kappa"] == 42.5
    finally:
        v.stop()


def test_no_traversal_disables_toggle(connect):
    m = loop_map()
    m.traversal = None
    v = start_viewer(MinimalBackend(FakeBackend([m])), port=0)
    try:
        s = connect(v)
        assert s.layers.level.traversal is None and s.map_panel.traversal_show.disabled
        assert s.layers.floor.kind == "traversed area"  # from the edges' polylines
    finally:
        v.stop()


# ---------------------------------------------------------------------- per-browser state
def test_each_browser_has_its_own_query_gui_and_overlays(viewer, connect, backend):
    a, b = connect(viewer), connect(viewer)
    assert a.client_id != b.client_id and len(viewer.sessions) == 2
    a.query_panel.text.value = "red fire extinguisher"
    a.query_panel.search.value = True
    assert a.layers.query.goal is not None and a.layers.heatmap.image is not None
    assert b.layers.query.goal is None and b.layers.heatmap.image is None and b.last_response is None
    assert b.query_panel.text.value == "" and "No query yet" in b.query_panel.result.content
    assert a.query_panel.text is not b.query_panel.text  # separate GUI handles
    np.testing.assert_array_equal(b.layers.level.nodes.colors,
                                  np.tile(C.NODE_COLOR, (len(b.layers.level.nodes.points), 1)))
    # B moves to another level and searches there; A keeps its level, goal and camera.
    a_goal = np.asarray(a.layers.query.goal.position).copy()
    a_cam = a.camera_target
    b.select("campus", "L2")
    b.run_query("a desk", heatmap=False)
    assert (a.site_id, a.level) == ("campus", "L1") and (b.site_id, b.level) == ("campus", "L2")
    np.testing.assert_array_equal(a.layers.query.goal.position, a_goal)
    assert a.camera_target is a_cam
    assert backend.requests[-1]["start"]["level_name"] == "L2"
    # A session goes away with its browser.
    assert viewer.session(a.client_id) is a


def test_disconnected_browser_session_is_dropped(viewer, backend):
    from web_fakes import HeadlessClient

    c = HeadlessClient(viewer.url)
    s = viewer.session(None, timeout=10)
    assert s.ready.wait(10)
    c.close()
    import time

    end = time.monotonic() + 10
    while viewer.sessions and time.monotonic() < end:
        time.sleep(0.02)
    assert not viewer.sessions
    backend.publish(fleet_request("after"), backend.answer(fleet_request("after")))
    assert viewer.wait_live(5.0) and s.client_id not in viewer.sessions


# ---------------------------------------------------------------------- live fleet
def test_live_fleet_is_shared_and_tagged_by_client_id(viewer, connect, backend):
    a, b = connect(viewer), connect(viewer)
    assert viewer.live.on and backend.subscriber_count == 1  # one subscription for all browsers
    req = fleet_request("the loading dock", client_id="amr-07")
    resp = backend.answer(req)
    frozen = copy.deepcopy(resp)
    backend.publish(req, resp)  # as if fleet software had POSTed it
    assert viewer.wait_live(5.0)
    assert resp == frozen
    for s in (a, b):
        (seq, h), = s.layers.live.goals.items()
        np.testing.assert_allclose(world_pos(s, h), camera_pose_of(resp["goal"])[:3], atol=TOL)
        assert list(s.layers.live.tags) == ["amr-07"] and s.layers.live.tags["amr-07"].text == "amr-07"
        assert "[amr-07] 'the loading dock'" in s.live_panel.list.content
        coarse, _ = path_points(resp)
        np.testing.assert_allclose(seg_world(s, s.layers.live.routes[seq][0], lift=True)[:, 0], coarse[:-1],
                                   atol=TOL)
    # A browser's own query is not a fleet query, and it stays in that browser.
    a.run_query("a bench", heatmap=False)
    assert viewer.wait_live(5.0) and len(viewer.live.entries) == 1
    assert b.layers.query.goal is None


def test_live_list_keeps_the_last_n_and_tags_each_robot_once(backend, connect):
    v = start_viewer(backend, port=0, config=ViewerConfig(live_keep=4, live_routes=2))
    try:
        s = connect(v)
        for i in range(7):
            r = fleet_request(f"query {i}", x=5000.0 + i, client_id=f"amr-{i % 2}")
            backend.publish(r, backend.answer(r))
        assert v.wait_live(5.0)
        assert [e.text for e in v.live.entries] == ["query 6", "query 5", "query 4", "query 3"]
        assert [e.client_id for e in v.live.entries] == ["amr-0", "amr-1", "amr-0", "amr-1"]
        assert len(s.layers.live.goals) == 4 and len(s.layers.live.routes) == 2  # routes of the newest 2
        assert sorted(s.layers.live.tags) == ["amr-0", "amr-1"]  # one tag per robot, not per query
        assert len(s.live_panel.entry.options) == 4 and "query 6" in s.live_panel.entry.options[0]
        # Colours follow the robot.
        cols = {e.client_id: tuple(np.asarray(s.layers.live.goals[e.seq].color).tolist()) for e in v.live.entries}
        assert cols["amr-0"] == C.client_color("amr-0") and cols["amr-1"] == C.client_color("amr-1")
        # A query on another level is listed but not drawn here.
        r = fleet_request("upstairs", level="L2", client_id="amr-9")
        backend.publish(r, backend.answer(r))
        assert v.wait_live(5.0)
        assert "amr-9" not in s.layers.live.tags and "(other level)" in s.live_panel.list.content
        # Live off: unsubscribed and cleared, for every browser.
        s.live_panel.live.value = False
        assert backend.subscriber_count == 0 and not s.layers.live.goals
        assert not v.live.entries and "off" in s.live_panel.list.content
        s.live_panel.live.value = True
        assert backend.subscriber_count == 1
    finally:
        v.stop()
    assert backend.subscriber_count == 0


def test_clicking_a_live_query_shows_its_route_and_goal_and_follow_live(viewer, connect, backend):
    s = connect(viewer)
    r1, r2 = fleet_request("north gate", x=5010.0, client_id="amr-1"), fleet_request("south gate", client_id="amr-2")
    for r in (r1, r2):
        backend.publish(r, backend.answer(r))
    assert viewer.wait_live(5.0)
    old = viewer.live.entries[1]
    s._on_live_click(old.seq)  # what its goal marker's on_click calls
    assert s.selected_live == old.seq and s.layers.live.selected_seq == old.seq
    coarse, _ = path_points(old.response)
    sel = s.layers.live.selected
    np.testing.assert_allclose(seg_world(s, sel[0], lift=True)[:, 0], coarse[:-1], atol=TOL)
    assert tuple(np.asarray(sel[0].colors).reshape(-1)[:3]) == C.SELECTED_COLOR
    assert "amr-1" in s.live_panel.details.content and "north gate" in s.live_panel.details.content
    assert s.live_panel.entry.value.startswith(f"{old.seq} ")
    # The dropdown selects too.
    s.live_panel.entry.value = s.live_panel.entry.options[0]
    assert s.selected_live == viewer.live.entries[0].seq
    # Follow live: each new fleet query is selected and framed, even on another level.
    s.live_panel.follow.value = True
    r3 = fleet_request("upstairs", level="L2", client_id="amr-3")
    backend.publish(r3, backend.answer(r3))
    assert viewer.wait_live(5.0)
    assert s.level == "L2" and s.selected_live == viewer.live.entries[0].seq
    assert "upstairs" in s.live_panel.details.content


def test_live_callback_never_raises(session, viewer, backend):
    backend.publish({"site_id": "campus"}, {"goal": {"pose": "garbage"}})
    backend.publish({}, None)
    assert viewer.wait_live(5.0)
    assert not session.layers.live.goals


def test_map_replaced_is_redrawn(session, backend):
    backend.maps[("campus", "L1")] = loop_map("campus", "L1", n=25, seed=5)
    session.run_query("a sign")
    assert len(session.layers.level.nodes.points) == 25 and len(session.layers.level.nodes.colors) == 25


def test_refresh_sites_redraws_replaced_level(viewer, session, backend):
    s = session
    nodes = s.layers.level.nodes
    viewer.refresh_sites()  # nothing changed: nothing redrawn
    assert s.layers.level.nodes is nodes
    backend.maps[("campus", "L1")] = loop_map("campus", "L1", n=33, seed=7)
    viewer.refresh_sites()  # what the service calls when the registry changes
    assert len(s.layers.level.nodes.points) == 33
    del backend.maps[("campus", "L1")]
    viewer.refresh_sites()
    assert (s.site_id, s.level) == ("campus", "L2")


def test_no_sites_then_progress_then_reload(backend, connect):
    empty = FakeBackend([])
    v = start_viewer(empty, port=0)
    try:
        s = connect(v)
        assert s.site_id is None and "No maps are loaded" in s.status.status.content
        with pytest.raises(ViewerError):
            s.run_query("anything")
        v.set_progress({"state": "building_demo", "stage": "training L1", "progress": 0.4, "detail": "simulated"})
        assert s.status.progress.visible and s.status.progress.value == pytest.approx(40.0)
        assert "training L1" in s.status.progress_text.content and "40%" in s.status.progress_text.content
        assert "Starting (training L1)" in s.status.status.content
        v.set_progress({"state": "loading", "detail": "loading maps from the database", "progress": None})
        assert not s.status.progress.visible and "loading maps" in s.status.status.content  # no bar, just the state
        v.set_progress({"state": "ready"})
        assert not s.status.progress.visible
        empty.maps = backend.maps
        s.map_panel.reload.value = True
        assert (s.site_id, s.level) == ("campus", "L1") and s.layers.level.nodes is not None
    finally:
        v.stop()


def test_progress_polled_from_the_backend_until_ready(backend, connect):
    states = [{"state": "building_demo", "stage": "simulating", "progress": 0.02},
              {"state": "building_demo", "stage": "training L1", "progress": 0.5}, {"state": "ready"}]
    seen = []
    backend.progress = lambda: seen.append(1) or states[min(len(seen) - 1, len(states) - 1)]
    v = start_viewer(backend, port=0)
    try:
        s = connect(v)
        import time

        end = time.monotonic() + 10
        while len(seen) < 3 and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(0.2)
        assert len(seen) == 3 and not s.status.progress.visible and s.site_id == "campus"
    finally:
        v.stop()


def test_stop_frees_port(backend):
    v = start_viewer(backend, port=0)
    url = v.url
    v.stop()
    v.stop()  # idempotent
    with pytest.raises(OSError):
        urllib.request.urlopen(url, timeout=2)


def test_evicted_level_listed_and_loaded_when_chosen(session, backend):
    """A level the service evicted under its memory budget (``resident: false``) is listed and
    loads when chosen (issue 24)."""
    s = session
    listed = backend.list_sites

    def with_evicted():
        sites = listed()
        for site in sites:
            for lv in site["levels"]:
                lv["resident"] = not (site["site_id"] == "campus" and lv["level_name"] == "L2"
                                      and ("campus", "L2") not in loaded)
        return sites

    loaded: set = set()
    get_map = backend.get_map
    backend.list_sites = with_evicted
    backend.get_map = lambda site, level: loaded.add((site, level)) or get_map(site, level)
    s.refresh_sites()
    assert "L2" in s.map_panel.level.options and not s.resident("campus", "L2")
    s.map_panel.level.value = "L2"
    assert (s.site_id, s.level) == ("campus", "L2") and ("campus", "L2") in loaded
    assert s.resident("campus", "L2")  # listed again after the load

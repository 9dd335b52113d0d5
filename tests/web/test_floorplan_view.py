"""The floor plan in the viewer: a Nav2 map drawn as a textured ground plane at its world
coordinates (origin, resolution, Nav2's y-flip), and the heatmap only on its free cells."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from web_fakes import FakeBackend, loop_map
from lamp_core.floorplan import read_nav2_map
from web import colors as C
from web import start_viewer
from web.scene import block_downsample_plan, heatmap_mask, plan_layout

RES = 0.5
W, H = 100, 90  # pixels: 50 m x 45 m


def nav2_plan(tmp_path, origin):
    """A plan over the fake loop (radius 20 m around FAR): free everywhere except one
    building block in the image's TOP-LEFT corner (north-west) and a wall along its bottom row."""
    img = np.full((H, W), 254, np.uint8)
    img[:20, :30] = 0  # image rows 0-19 = the northernmost 10 m, columns 0-29 = the western 15 m
    img[-1, :] = 0  # the image's bottom row = the southern edge (grid row 0, at the origin)
    Image.fromarray(img).save(tmp_path / "site.pgm")
    (tmp_path / "map.yaml").write_text(f"image: site.pgm\nresolution: {RES}\norigin: [{origin[0]}, {origin[1]}, 0.0]\n"
                                       f"negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return read_nav2_map(tmp_path / "map.yaml")


@pytest.fixture
def planned(tmp_path, connect):
    m = loop_map("campus", "L1")
    lo = m.graph.poses[:, :2].min(0)
    origin = (float(lo[0]) - 5.0, float(lo[1]) - 2.5)
    m.floorplan = nav2_plan(tmp_path, origin)
    backend = FakeBackend([m])
    v = start_viewer(backend, port=0)
    try:
        yield connect(v), m, origin, backend
    finally:
        v.stop()


def test_plan_texture_lands_at_origin_plus_size_with_nav2_rows_flipped(planned):
    s, m, origin, _ = planned
    floor = s.layers.floor
    assert floor.kind == "floor plan" and "floor plan 100×90 cells of 0.5 m" in s.map_panel.info.content
    plane = floor.plane
    assert plane.render_width == pytest.approx(W * RES) and plane.render_height == pytest.approx(H * RES)
    centre = s.frame.to_world(np.asarray(plane.position, dtype=np.float64))
    np.testing.assert_allclose(centre[:2], [origin[0] + W * RES / 2, origin[1] + H * RES / 2], atol=1e-3)
    assert centre[2] < m.elevation  # under everything
    img = floor.image  # texture row 0 lies at the plane's -y edge (viser), = grid row 0 (Nav2 origin)
    occ, free = np.array(C.FLOOR_OCCUPIED_COLOR), np.array(C.FLOOR_FREE_COLOR)
    assert (img[0, :, :3] == occ).all()  # the PGM's bottom row (the wall) is at the origin's y
    assert (img[H - 20:, :30, :3] == occ).all() and (img[H - 21, :30, :3] == free).all()  # building: north-west
    assert (img[1:H - 20, :, :3] == free).all()
    # The building block's world rectangle, from the plan, is where the texture says it is.
    assert not m.floorplan.is_free(np.array([[origin[0] + 1.0, origin[1] + H * RES - 1.0]]))[0]
    assert m.floorplan.is_free(np.array([[origin[0] + 1.0, origin[1] + 2.0]]))[0]


def test_heatmap_mask_is_the_plans_free_cells_or_near_visited(planned):
    s, m, origin, backend = planned
    s.run_query("a bench")
    hm = s.heatmap
    plan_free = m.floorplan.is_free(np.stack(np.meshgrid(hm["xs"], hm["ys"]), -1).reshape(-1, 2)).reshape(
        hm["sims"].shape)
    X, Y = np.meshgrid(hm["xs"], hm["ys"])
    from scipy.spatial import cKDTree

    d, _ = cKDTree(s.visited_xy).query(np.stack([X.ravel(), Y.ravel()], 1))
    near = (d <= s.visit_radius()).reshape(X.shape)
    np.testing.assert_array_equal(hm["mask"], plan_free | near)
    from test_viewer import cell_samples

    s.heatmap_panel.opacity.value = 1.0
    cells, floor = cell_samples(s)
    lo, hi = s.color_range
    np.testing.assert_array_equal(cells[hm["mask"]], C.viridis(hm["sims"][hm["mask"]], lo, hi))
    # Off the mask the texture shows the plan: the building block's slate, never a heatmap colour.
    off = ~hm["mask"]
    assert off.any() and (cells[off] == floor[off]).all()
    assert (floor[off] == C.FLOOR_OCCUPIED_COLOR).all(-1).any()
    # "visited" ignores the plan.
    s.heatmap_panel.mask.value = "visited"
    np.testing.assert_array_equal(s.heatmap["mask"], near)


def test_scene_heatmap_mask_unit():
    class Plan:  # free where x < 0
        def is_free(self, xy):
            return xy[:, 0] < 0

    xs, ys = np.array([-1.5, -0.5, 0.5, 1.5]), np.array([0.0, 1.0])
    m = heatmap_mask(xs, ys, plan=Plan(), visited_xy=np.array([[1.5, 1.0]]), radius=0.1)
    assert m.tolist() == [[True, True, False, False], [True, True, False, True]]
    assert heatmap_mask(xs, ys).all()


def test_block_downsample_keeps_walls_and_layout_grows_to_whole_blocks(tmp_path):
    grid = np.zeros((5, 7), np.int8)
    grid[4, 6] = 100
    grid[0, 0] = -1
    small, f = block_downsample_plan(grid, 3)
    assert f == 3 and small.shape == (2, 3) and small[1, 2] == 100 and small[0, 0] == 0
    plan = nav2_plan(tmp_path, (0.0, 0.0))
    centre, w, h, yaw = plan_layout(plan, 1)
    assert (w, h, yaw) == (W * RES, H * RES, 0.0) and centre == pytest.approx([W * RES / 2, H * RES / 2])
    _, w3, h3, _ = plan_layout(plan, 3)
    assert (w3, h3) == (102 * RES, 90 * RES)

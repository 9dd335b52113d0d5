"""Floor plans: Nav2 map.yaml + PGM read as Nav2's map_io does, written back, made by the
simulator from its own world, stored in bundles and attached by ``lamp import nav2-map``."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image

from lamp_core.floorplan import (FREE, OCCUPIED, UNKNOWN, FloorPlan, FloorPlanError, occupancy_from_image, plan_from_boxes,
                                 read_nav2_map, write_nav2_map)


def _nav2(tmp_path, pixels, *, origin=(10.0, 20.0, 0.0), res=0.5, extra="", negate=0, name="m.pgm"):
    Image.fromarray(np.asarray(pixels, dtype=np.uint8), mode="L").save(tmp_path / name)
    y = tmp_path / "map.yaml"
    y.write_text(f"image: {name}\nresolution: {res}\norigin: [{origin[0]}, {origin[1]}, {origin[2]}]\n"
                 f"negate: {negate}\noccupied_thresh: 0.65\nfree_thresh: 0.196\n{extra}")
    return y


# 3 rows x 4 columns as an image: row 0 is the TOP of the map.
PIXELS = [[0, 254, 254, 254],
          [254, 254, 254, 254],
          [254, 254, 254, 205]]


def test_image_rows_flip_to_grid_rows_and_cells_land_at_origin_plus_resolution(tmp_path):
    plan = read_nav2_map(_nav2(tmp_path, PIXELS))
    assert plan.shape == (3, 4)
    # The image's top-left pixel (occupied) is the grid's last row (largest y), first column.
    assert plan.grid[2, 0] == OCCUPIED and plan.grid[0, 0] == FREE
    # The image's bottom-right pixel (205) is unknown: grid row 0 (at the origin), last column.
    assert plan.grid[0, 3] == UNKNOWN
    x, y = plan.cell_centres()
    assert (x[0, 0], y[0, 0]) == pytest.approx((10.25, 20.25))  # origin = lower-left corner of cell [0, 0]
    assert (x[2, 0], y[2, 0]) == pytest.approx((10.25, 21.25))
    assert (x[0, 3], y[0, 3]) == pytest.approx((11.75, 20.25))
    assert plan.centre_xy() == pytest.approx([11.0, 20.75])
    assert plan.size_m == (2.0, 1.5)
    # World lookups: the occupied pixel's area, a free one, the unknown one, outside the map.
    assert plan.is_free(np.array([[10.1, 21.4], [10.4, 20.1], [11.9, 20.1], [9.9, 20.1], [10.1, 21.6]])).tolist() \
        == [False, True, False, False, False]


def test_origin_yaw_rotates_the_plan_about_its_lower_left_corner(tmp_path):
    plan = read_nav2_map(_nav2(tmp_path, PIXELS, origin=(1.0, 2.0, math.pi / 2)))
    x, y = plan.cell_centres()
    # +90°: the map's x axis points along world +y, its y axis along world -x.
    assert (x[0, 0], y[0, 0]) == pytest.approx((1.0 - 0.25, 2.0 + 0.25))
    assert (x[0, 3], y[0, 3]) == pytest.approx((1.0 - 0.25, 2.0 + 1.75))
    row, col, inside = plan.world_to_cell(np.array([[x[2, 0], y[2, 0]]]))
    assert (row[0], col[0], inside[0]) == (2, 0, True)


def test_thresholds_negate_and_modes_follow_nav2(tmp_path):
    px = [[0, 100, 200, 255]]  # occupancy p = 1 - v/255: 1.0, 0.61, 0.22, 0.0
    assert read_nav2_map(_nav2(tmp_path, px)).grid[0].tolist() == [OCCUPIED, UNKNOWN, UNKNOWN, FREE]
    y = _nav2(tmp_path, px, negate=1)  # white means occupied: p = v/255
    assert read_nav2_map(y).grid[0].tolist() == [FREE, UNKNOWN, OCCUPIED, OCCUPIED]  # 0, .39, .78, 1
    scale = read_nav2_map(_nav2(tmp_path, px, extra="mode: scale\n")).grid[0].tolist()

    def scaled(v):
        return round((1 - v / 255 - 0.196) / (0.65 - 0.196) * 100)

    assert scale == [OCCUPIED, scaled(100), scaled(200), FREE]
    assert read_nav2_map(_nav2(tmp_path, px, extra="mode: raw\n")).grid[0].tolist() == [0, 100, UNKNOWN, UNKNOWN]


@pytest.mark.parametrize("image_name", ["map.pgm", "map.png"])
def test_write_then_read_gives_the_same_grid(tmp_path, image_name):
    plan = read_nav2_map(_nav2(tmp_path, PIXELS, origin=(-3.5, 7.25, 0.1)))
    y = write_nav2_map(plan, tmp_path / "out", image_name=image_name)
    back = read_nav2_map(y)
    np.testing.assert_array_equal(back.grid, plan.grid)
    assert back.origin == pytest.approx(plan.origin) and back.resolution == plan.resolution
    with Image.open(tmp_path / "out" / image_name) as im:  # map_saver's trinary values
        assert im.format == ("PNG" if image_name.endswith("png") else "PPM")
        assert im.mode == "L" and sorted(set(np.asarray(im).ravel().tolist())) == [0, 205, 254]
    with pytest.raises(FloorPlanError, match=".pgm or .png"):
        write_nav2_map(plan, tmp_path / "out", image_name="map.bmp")


def test_a_city_sized_plan_is_small_as_png(tmp_path):
    """2000 x 2000 cells (a 1 km site at 0.5 m) of blocks and roads: PNG stays far below PGM."""
    plan = plan_from_boxes([0, 0], [1000, 1000], np.array([[x, y, x + 60, y + 60] for x in range(20, 980, 80)
                                                           for y in range(20, 980, 80)]), 0.5)
    write_nav2_map(plan, tmp_path, image_name="map.png")
    write_nav2_map(plan, tmp_path, yaml_name="pgm.yaml", image_name="map.pgm")
    png, pgm = (tmp_path / "map.png").stat().st_size, (tmp_path / "map.pgm").stat().st_size
    assert pgm > 4_000_000 and png < pgm / 50


@pytest.mark.parametrize("yaml_text, what", [
    ("image: m.pgm\norigin: [0, 0, 0]\n", "resolution"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0]\n", "origin"),
    ("image: m.pgm\nresolution: -1\norigin: [0, 0, 0]\n", "resolution"),
    ("resolution: 0.05\norigin: [0, 0, 0]\n", "image"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nmode: fancy\n", "mode"),
    ("image: missing.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n", "missing.pgm"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nfree_thresh: 0.9\n", "free_thresh"),
    ("[1, 2]", "mapping"),
    (b"\x89PNG\r\n\x1a\n\xff\xfe", "UTF-8"),
])
def test_bad_maps_are_refused_naming_the_key(tmp_path, yaml_text, what):
    Image.fromarray(np.zeros((2, 2), np.uint8)).save(tmp_path / "m.pgm")
    if isinstance(yaml_text, bytes):
        (tmp_path / "map.yaml").write_bytes(yaml_text)
    else:
        (tmp_path / "map.yaml").write_text(yaml_text)
    with pytest.raises(FloorPlanError, match=what):
        read_nav2_map(tmp_path / "map.yaml")


def test_plan_from_boxes_marks_box_cells_occupied_and_the_rest_free():
    plan = plan_from_boxes([0, 0], [10, 6], np.array([[2.0, 2.0, 4.0, 4.0]]), 0.5, margin_m=0.5)
    assert plan.origin == (-0.5, -0.5, 0.0) and plan.shape == (14, 22)
    assert plan.is_free(np.array([[1.0, 1.0], [3.0, 3.0], [9.0, 5.0], [-0.25, 3.0]])).tolist() == \
        [True, False, True, False]
    r, c, _ = plan.world_to_cell(np.array([[-0.25, 3.0]]))
    assert plan.grid[r[0], c[0]] == UNKNOWN  # the margin outside the site


def test_floor_plan_rejects_bad_values():
    with pytest.raises(FloorPlanError, match="resolution"):
        FloorPlan(grid=np.zeros((2, 2)), resolution=0.0, origin=(0, 0, 0))
    with pytest.raises(FloorPlanError, match="origin"):
        FloorPlan(grid=np.zeros((2, 2)), resolution=1.0, origin=(0, float("nan"), 0))
    with pytest.raises(FloorPlanError, match="non-empty"):
        FloorPlan(grid=np.zeros((0, 2)), resolution=1.0, origin=(0, 0, 0))


def test_simulated_site_has_a_nav2_map_of_its_own_world_in_capture_and_bundle(tiny_site):
    from lamp_core.bundle import load_bundle
    from lamp_core.sim import build_world, sim_config, _rng_streams

    plan = read_nav2_map(tiny_site["capture"] / "map.yaml")
    cfg = sim_config("tiny", 0)
    s = _rng_streams(cfg.seed)
    world = build_world(cfg, s["layout"], s["objects"])
    centres = (world.boxes[:, :2] + world.boxes[:, 2:]) / 2
    assert not plan.is_free(centres).any(), "building centres must be occupied"
    road = world.roads[:, :2] + 0.5 * (world.roads[:, 2:] - world.roads[:, :2])  # mid-points of centrelines
    assert plan.is_free(road).all(), "road centrelines must be free"
    m = load_bundle(tiny_site["bundle"])
    assert m.floorplan is not None
    np.testing.assert_array_equal(m.floorplan.grid, plan.grid)
    # The robot drove where the plan is free.
    assert plan.is_free(m.graph.poses[:, :2]).mean() > 0.99
    meta = json.loads((tiny_site["bundle"] / "bundle.json").read_text())
    assert {"floorplan.yaml", "floorplan.png"} <= set(meta["files"]) and meta["floorplan"]["occupied_cells"] > 0


def test_cli_attaches_a_nav2_map_to_a_bundle_and_refuses_the_wrong_level(tiny_site, tmp_path, capsys):
    import shutil

    from lamp_core.bundle import load_bundle, verify_bundle
    from lamp_core.cli import main

    bundle = tmp_path / "b"
    shutil.copytree(tiny_site["bundle"], bundle)
    y = _nav2(tmp_path, PIXELS, origin=(0.0, 0.0, 0.0))
    assert main(["import", "nav2-map", str(y), "--site", "sim-tiny", "--level", "L1", "--bundle", str(bundle)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["floorplan"]["width"] == 4
    verify_bundle(bundle)
    assert load_bundle(bundle).floorplan.shape == (3, 4)
    assert main(["import", "nav2-map", str(y), "--site", "sim-tiny", "--level", "L2", "--bundle", str(bundle)]) == 2
    assert "not of --site sim-tiny --level L2" in capsys.readouterr().err


@pytest.mark.parametrize("mode", ["trinary", "scale", "raw"])
def test_pixel_rule_reads_uint8_as_the_float64_mean_did(tmp_path, mode):
    """The image is read as uint8 (not an 8x float64 copy at load); every cell is the one the float64
    channel mean gives, on random RGBA pixels."""
    rng = np.random.default_rng(5)
    rgba = rng.integers(0, 256, size=(37, 53, 4), dtype=np.uint8)
    rgba[..., 3] = np.where(rng.random((37, 53)) < 0.2, 128, 255)
    Image.fromarray(rgba, mode="RGBA").save(tmp_path / "m.png")
    got = occupancy_from_image(tmp_path / "m.png", mode=mode, occupied_thresh=0.65, free_thresh=0.25)
    want = np.empty(rgba.shape[:2], dtype=np.int8)
    for (i, j), _ in np.ndenumerate(want):  # Nav2's map_io rule, pixel by pixel, from float64 channels
        px = [float(c) for c in rgba[i, j]]
        shade = sum(px[:3]) / 3.0 / 255.0
        occ = 1.0 - shade
        if mode == "raw":
            v = round(shade * 255.0)
            cell = v if FREE <= v <= OCCUPIED else UNKNOWN
        elif mode == "scale" and px[3] < 255:  # scale: a transparent pixel is unknown
            cell = UNKNOWN
        elif occ > 0.65:
            cell = OCCUPIED
        elif occ < 0.25:
            cell = FREE
        elif mode == "scale":
            cell = int(np.rint((occ - 0.25) / 0.4 * 100.0))
        else:
            cell = UNKNOWN
        want[i, j] = cell
    np.testing.assert_array_equal(got, want[::-1])

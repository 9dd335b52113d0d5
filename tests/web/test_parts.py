"""Colour maps, geometry helpers, JSON conversions and config of the viewer (no server)."""

from __future__ import annotations

import numpy as np
import pytest

from lamp_core.errors import ConfigError
from web import colors as C
from web.backend import ViewerBackend, ViewerBackendExtras, check_backend, optional_method
from web.config import ViewerConfig
from web.convert import (ResponseError, camera_pose_of, path_points, pose_from_json, pose_of, pose_to_json,
                         wxyz_to_xyzw, xyzw_to_wxyz)
from web.scene import (downsample_grid, edge_segments, heatmap_layout, path_segments, polyline_segments,
                       ray_plane_z, upsample_factor)


def test_viridis_endpoints_and_monotone_green():
    v = np.linspace(-0.3, 0.9, 50)
    rgb = C.viridis(v, -0.3, 0.9)
    assert rgb.shape == (50, 3) and rgb.dtype == np.uint8
    assert tuple(rgb[0]) == (0x44, 0x01, 0x54)  # viridis dark purple
    assert tuple(rgb[-1]) == (0xFD, 0xE7, 0x25)  # viridis yellow
    assert np.all(np.diff(C.VIRIDIS_LUT[:, 1].astype(int)) >= 0)
    assert C.VIRIDIS_LUT[-1, 1] - C.VIRIDIS_LUT[0, 1] > 200
    # Out-of-range values clip; NaN maps to the lowest colour.
    out = C.viridis(np.array([-5.0, 5.0, np.nan]), 0.0, 1.0)
    assert tuple(out[0]) == tuple(C.VIRIDIS_LUT[0]) and tuple(out[1]) == tuple(C.VIRIDIS_LUT[-1])
    assert tuple(out[2]) == tuple(C.VIRIDIS_LUT[0])


def test_viridis_scalar_inverts_viridis():
    v = np.random.default_rng(0).uniform(0, 1, 200)
    t, dist = C.viridis_scalar(C.viridis(v, 0.0, 1.0))
    assert np.all(dist == 0)
    np.testing.assert_allclose(t, v, atol=2 / 255)  # neighbouring table entries can round alike
    _, d_grey = C.viridis_scalar(np.array([[128, 128, 128], [255, 255, 255]]))
    assert np.all(d_grey > 30)


def test_value_range():
    assert C.value_range(np.array([0.2, 0.5]), np.array([[np.nan, -0.1]])) == (-0.1, 0.5)
    lo, hi = C.value_range(np.array([0.3, 0.3]))
    assert lo < 0.3 < hi
    assert C.value_range(None) == (0.0, 1.0)


def test_heatmap_image_repeats_cells_and_keeps_rows():
    sims = np.array([[0.0, 1.0, np.nan], [0.5, 0.25, 1.0]])  # [H=2, W=3]
    img = C.heatmap_image(sims, 0.0, 1.0, 4)
    assert img.shape == (8, 12, 4)
    assert tuple(img[0, 0, :3]) == tuple(C.VIRIDIS_LUT[0])
    assert tuple(img[3, 7, :3]) == tuple(C.VIRIDIS_LUT[-1])  # cell (0, 1)
    assert img[0, 8, 3] == 0 and img[0, 0, 3] == 255  # NaN cell transparent
    assert tuple(img[4, 0, :3]) == tuple(C.viridis(np.array([0.5]), 0, 1)[0])  # row 1 stays row block 1
    assert np.all(img[:4, :4] == img[0, 0])  # crisp: one colour per block
    with pytest.raises(ValueError):
        C.heatmap_image(sims, 0, 1, 0)


def test_polyline_segments_never_join_polylines():
    a = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float)
    b = np.array([[5, 5, 0], [6, 5, 0]], float)
    segs = polyline_segments([a, b, np.zeros((1, 3))])
    assert segs.shape == (3, 2, 3)
    np.testing.assert_array_equal(segs[1], [[1, 0, 0], [2, 0, 0]])
    np.testing.assert_array_equal(segs[2], [[5, 5, 0], [6, 5, 0]])
    assert polyline_segments([]).shape == (0, 2, 3)


def test_edge_and_path_segments():
    pos = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]], float)
    e = edge_segments(pos, np.array([[0, 2]]))
    np.testing.assert_array_equal(e[0], [pos[0], pos[2]])
    p = path_segments(pos)
    assert p.shape == (2, 2, 3) and np.all(p[1] == [pos[1], pos[2]])
    assert path_segments(pos[:1]).shape == (0, 2, 3)


def test_ray_plane():
    hit = ray_plane_z(np.array([1.0, 2.0, 10.0]), np.array([0.0, 0.6, -0.8]), 2.0)
    np.testing.assert_allclose(hit, [1.0, 8.0, 2.0])
    assert ray_plane_z(np.array([0, 0, 10.0]), np.array([1.0, 0, 0]), 2.0) is None  # parallel
    assert ray_plane_z(np.array([0, 0, 10.0]), np.array([0, 0, 1.0]), 2.0) is None  # away


def test_downsample_grid_keeps_peak_and_bounds():
    xs = np.arange(10) * 0.5 + 0.25
    ys = np.arange(7) * 0.5 + 0.25
    sims = np.zeros((7, 10), np.float32)
    sims[6, 9] = 1.0
    nxs, nys, out = downsample_grid(xs, ys, sims, 20)
    assert out.size <= 20 and out.shape == (len(nys), len(nxs))
    assert out.max() == 1.0 and out[-1, -1] == 1.0
    # The coarse grid starts where the fine one starts.
    f = (nxs[1] - nxs[0]) / 0.5
    assert f == int(f) and nxs[0] - (nxs[1] - nxs[0]) / 2 == pytest.approx(0.0)
    same = downsample_grid(xs, ys, sims, 1000)
    assert same[2].shape == (7, 10)


def test_heatmap_layout_and_upsample():
    xs = np.array([10.5, 11.5, 12.5])
    ys = np.array([-1.0, 1.0])
    c, w, h = heatmap_layout(xs, ys, 1.5)
    np.testing.assert_allclose(c, [11.5, 0.0, 1.5])
    assert (w, h) == (3.0, 4.0)
    assert upsample_factor((100, 200), 1024, 8) == 5
    assert upsample_factor((3000, 10), 1024, 8) == 1
    assert upsample_factor((2, 2), 1024, 8) == 8


def test_quaternion_order_conversion():
    q_xyzw = np.array([0.1, 0.2, 0.3, 0.927])
    wxyz = xyzw_to_wxyz(q_xyzw)
    np.testing.assert_array_equal(wxyz, [0.927, 0.1, 0.2, 0.3])
    np.testing.assert_array_equal(wxyz_to_xyzw(wxyz), q_xyzw)


def test_pose_json_round_trip_and_errors():
    p = np.array([1.0, 2.0, 3.0, 0.0, 0.0, 0.6, 0.8])
    c = np.array([1.0, 2.0, 4.2, 0.5, -0.5, 0.5, -0.5])
    item = {"level_name": "L1", "pose": pose_to_json(p), "camera_pose": pose_to_json(c), "yaw": 0.3}
    np.testing.assert_allclose(pose_from_json(pose_to_json(p)), p)
    np.testing.assert_allclose(pose_of(item), p)
    np.testing.assert_allclose(camera_pose_of(item), c)
    with pytest.raises(ResponseError, match="/goal/pose/orientation/w"):
        pose_of({"pose": {"position": {"x": 0, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0}}},
                "/goal")
    with pytest.raises(ResponseError, match="/goal/camera_pose"):
        camera_pose_of({"pose": pose_to_json(p)}, "/goal")
    with pytest.raises(ResponseError, match="zero quaternion"):
        pose_from_json({"position": {"x": 0, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 0}})
    with pytest.raises(ResponseError, match="not a finite number"):
        pose_from_json({"position": {"x": float("nan"), "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0,
                                                                                         "w": 1}})


def test_path_points_read_the_answer_shape():
    def on_level(x):
        return {"level_name": "L1", "pose": pose_to_json([x, 0, 0, 0, 0, 0, 1]), "yaw": 0.0}

    c, f = path_points({"coarse_path": {"waypoints": [on_level(0), on_level(1)]},
                        "fine_path": {"poses": [on_level(2), on_level(3)]}})
    np.testing.assert_array_equal(c[:, 0], [0, 1])
    np.testing.assert_array_equal(f[:, 0], [2, 3])
    c2, f2 = path_points({"coarse_path": {"waypoints": []}, "fine_path": {"poses": []}})
    assert c2.shape == f2.shape == (0, 3)
    with pytest.raises(ResponseError, match="/coarse_path/waypoints/1/pose"):
        path_points({"coarse_path": {"waypoints": [on_level(0), {"x": 1, "y": 0, "z": 0}]}, "fine_path": {"poses": []}})



def test_config_validation():
    with pytest.raises(ConfigError, match=r"ViewerConfig.live_keep = 0"):
        ViewerConfig(live_keep=0)
    with pytest.raises(ConfigError, match="heatmap_resolution_m"):
        ViewerConfig(heatmap_resolution_m=-1.0)
    with pytest.raises(ConfigError, match="start_yaw_deg"):
        ViewerConfig(start_yaw_deg=float("nan"))
    with pytest.raises(ConfigError, match="heatmap_mask"):
        ViewerConfig(heatmap_mask="buildings")
    with pytest.raises(ConfigError, match="heatmap_opacity"):
        ViewerConfig(heatmap_opacity=0.0)
    assert ViewerConfig().live_keep == 50  # the fleet list keeps the last 50 queries by default


def test_backend_protocol(backend):
    from web_fakes import MinimalBackend

    assert isinstance(backend, ViewerBackend) and isinstance(backend, ViewerBackendExtras)
    minimal = MinimalBackend(backend)
    assert isinstance(minimal, ViewerBackend) and not isinstance(minimal, ViewerBackendExtras)
    assert optional_method(minimal, "heatmap") is None
    assert optional_method(backend, "heatmap") is not None
    with pytest.raises(ValueError, match="not an optional"):
        optional_method(backend, "query")
    with pytest.raises(TypeError, match=r"missing \['get_map', 'query', 'subscribe'\]"):
        check_backend(type("B", (), {"list_sites": lambda self: []})())


def test_web_imports_neither_app_nor_torch():
    import subprocess
    import sys
    from pathlib import Path

    code = ("import sys, web; bad = [m for m in sys.modules if m.split('.')[0] in "
            "('app', 'torch', 'fastapi', 'sqlalchemy')]; print(bad); assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       cwd=Path(__file__).resolve().parents[2])
    assert r.returncode == 0, r.stdout + r.stderr


def test_fit_camera_sees_every_point_from_above_or_straight_down():
    from web.scene import fit_camera

    pts = np.array([[-10.0, -3.0, 0.0], [12.0, 8.0, 0.0], [0.0, 0.0, 2.0]])
    fov, aspect = 0.9, 16 / 9
    pos, look = fit_camera(pts, fov, aspect)
    axis = (look - pos) / np.linalg.norm(look - pos)
    rel = pts - pos
    assert np.all(np.arccos((rel @ axis) / np.linalg.norm(rel, axis=1)) < fov / 2) and pos[2] > 10
    pos, look = fit_camera(pts, fov, aspect, top_down=True)
    axis = (look - pos) / np.linalg.norm(look - pos)
    assert axis[2] < -0.999
    rel = pts - pos
    depth = -rel[:, 2]
    t = np.tan(fov / 2)
    assert np.all(np.abs(rel[:, 0]) / depth < t * aspect) and np.all(np.abs(rel[:, 1]) / depth < t)
    assert max(np.abs(rel[:, 0] / depth).max() / (t * aspect), np.abs(rel[:, 1] / depth).max() / t) > 0.7  # fills it


def test_traversed_grid_marks_cells_near_the_path():
    from web.scene import densify_polylines, traversed_grid

    pts = densify_polylines([np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])], 0.5)
    assert len(pts) == 21 and np.allclose(pts[-1], [10, 0, 0])
    grid, origin = traversed_grid(pts[:, :2], np.array([0.0, 0.0]), np.array([10.0, 0.0]), 0.5, 1.0)
    assert origin == (-1.0, -1.0) and grid.shape == (4, 24)
    assert (grid[1:3, 2:22] == 0).all() and grid[0, 0] == grid[3, 23] == -1  # corners are > 1 m away

"""The simulator: presets, world layout, trajectory, semantic camera, ground truth, l*."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import replace

import numpy as np
import pytest

from lamp_core.capture import read_capture
from lamp_core.encoders import MINILM_ID, get_encoder
from lamp_core.errors import ConfigError, LampError
from lamp_core.geometry import yaw_from_camera_quat
from lamp_core.sim import (CATALOGUE, LARGE_CATEGORIES, SENSOR_NOTE, SIM_PRESETS, SMALL_CATEGORIES,
                           SemanticCamera, SimConfig, SimObject, World, build_trajectory, build_world,
                           free_space_distance, plan_counts, segment_hits_obstacle,
                           segments_hit_boxes, sim_config, simulate, write_sim)


class HashEncoder:
    """Deterministic random unit vectors per text: fast, for geometry-only checks."""

    id = "test:hash"
    dim = 64

    def embed_text(self, texts):
        out = []
        for t in texts:
            seed = int.from_bytes(hashlib.sha256(t.encode()).digest()[:8], "little")
            v = np.random.default_rng(seed).standard_normal(self.dim)
            out.append(v / np.linalg.norm(v))
        return np.asarray(out, dtype=np.float32).reshape(len(texts), self.dim)


@pytest.fixture(scope="module")
def minilm():
    return get_encoder(MINILM_ID)


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory, minilm):
    return write_sim(tmp_path_factory.mktemp("sim") / "tiny", preset="tiny", seed=0)


@pytest.fixture(scope="module")
def tiny_truth(tiny_dir):
    return json.loads((tiny_dir / "truth.json").read_text())


def _cat(name):
    return next(c for c in CATALOGUE if c.name == name)


def _obj(i, name, x, y):
    c = _cat(name)
    return SimObject(id=f"o{i}", name=c.name, size_class=c.size_class,
                     center=np.array([x, y, c.size[2] / 2]), size=np.array(c.size), description=c.description,
                     queries=c.queries)


def _world(objects, boxes=()):
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return World(bounds_min=np.array([-50.0, -50.0]), bounds_max=np.array([50.0, 50.0]), boxes=boxes,
                 heights=np.full(len(boxes), 10.0), facades=["a grey concrete wall of a building"] * len(boxes),
                 objects=list(objects))


# ---------------------------------------------------------------------------- capture + truth


def test_tiny_capture_round_trip(tiny_dir, tiny_truth, minilm):
    cap = read_capture(tiny_dir, require_embeddings=True)
    assert cap.site == "sim-tiny" and cap.level == "L1"
    assert cap.encoder == MINILM_ID and cap.embedding_dim == 384 == cap.embeddings.shape[1]
    assert cap.meta["simulated"] is True and cap.meta["sensor"] == SENSOR_NOTE
    assert cap.meta["preset"] == "tiny" and cap.meta["seed"] == 0
    assert np.allclose(np.linalg.norm(cap.embeddings, axis=1), 1.0, atol=1e-5)
    again, truth = simulate(SIM_PRESETS["tiny"], minilm)
    assert np.allclose(cap.poses, again.poses, atol=1e-9)
    assert np.allclose(cap.embeddings, again.embeddings, atol=1e-6)
    assert np.array_equal(cap.trajectory_step, again.trajectory_step)
    assert json.loads(json.dumps(truth)) == tiny_truth

    t = tiny_truth
    assert t["format"] == "lamp-sim-truth/1" and t["site"] == "sim-tiny" and t["level"] == "L1"
    assert t["preset"] == "tiny" and t["seed"] == 0 and t["simulated"] is True
    assert t["success_radius_m"] > 0
    assert t["bounds"] == {"min": [0.0, 0.0], "max": [60.0, 60.0]}
    assert len(t["obstacles"]) == 3 and all(set(o) >= {"min", "max", "height"} for o in t["obstacles"])
    assert len(t["objects"]) == 8
    for o in t["objects"]:
        assert set(o) >= {"id", "name", "size_class", "center", "size", "sensor_description", "queries"}
        assert len(o["center"]) == 3 and len(o["size"]) == 3 and len(o["queries"]) >= 2
    assert len({o["id"] for o in t["objects"]}) == 8
    assert len(t["starts"]) >= 5 and all(len(s) == 4 for s in t["starts"])


def test_cameras_per_step_and_orientation(tiny_dir):
    cap = read_capture(tiny_dir)
    cfg = SIM_PRESETS["tiny"]
    steps = cap.trajectory_step
    assert np.all(np.diff(steps) >= 0)
    counts = np.bincount(steps)
    assert np.all(counts == cfg.n_cameras)
    pos = cap.poses[:, :3].reshape(-1, cfg.n_cameras, 3)
    assert np.allclose(pos, pos[:, :1], atol=1e-12)  # one robot position per step
    assert np.allclose(pos[..., 2], cfg.camera_height_m)
    yaw = yaw_from_camera_quat(cap.poses[:, 3:]).reshape(-1, cfg.n_cameras)
    gaps = np.mod(np.diff(yaw, axis=1), 2 * np.pi)
    assert np.allclose(gaps, 2 * np.pi / cfg.n_cameras, atol=1e-6)
    # the optical axis looks down by the configured pitch (OpenCV: camera z forward)
    from lamp_core.geometry import quat_to_matrix

    fwd = quat_to_matrix(cap.poses[:, 3:])[:, :, 2]
    assert np.allclose(np.arcsin(-fwd[:, 2]), np.deg2rad(cfg.camera_pitch_deg), atol=1e-6)


def test_preset_counts(tiny_dir):
    cap = read_capture(tiny_dir)
    assert 1000 <= len(cap) <= 2000
    tiny = plan_counts(SIM_PRESETS["tiny"])
    assert tiny["poses"] == len(cap) and tiny["objects"] == 8 and tiny["large"] == tiny["small"] == 4

    small = plan_counts(SIM_PRESETS["small"])
    assert 10_000 <= small["poses"] <= 15_000 and small["objects"] == 20 and small["size_m"] >= 120

    campus = plan_counts(SIM_PRESETS["campus"])
    assert campus["size_m"] >= 300 and campus["poses"] >= 50_000
    assert campus["objects"] >= 40 and campus["large"] == campus["small"] == campus["objects"] // 2


# ---------------------------------------------------------------------------- world layout


@pytest.mark.parametrize("preset", ["tiny", "campus"])
def test_objects_in_free_space_beside_roads(preset):
    cfg = SIM_PRESETS[preset]
    world = build_world(cfg)
    roads = cfg.road_lines
    names = [o.name for o in world.objects]
    assert len(set(names)) == len(names)
    for o in world.objects:
        fp = o.footprint
        assert np.all(fp[:2] >= world.bounds_min) and np.all(fp[2:] <= world.bounds_max)
        overlap = ((fp[0] < world.boxes[:, 2]) & (fp[2] > world.boxes[:, 0])
                   & (fp[1] < world.boxes[:, 3]) & (fp[3] > world.boxes[:, 1]))
        assert not overlap.any(), f"{o.name} overlaps a building"
        # off the road surface
        half = cfg.road_width_m / 2
        on_road_x = np.any((fp[0] < roads + half) & (fp[2] > roads - half))
        on_road_y = np.any((fp[1] < roads + half) & (fp[3] > roads - half))
        assert not (on_road_x or on_road_y), f"{o.name} stands on a road"
        offset = min(np.abs(roads - o.center[0]).min(), np.abs(roads - o.center[1]).min())
        assert offset <= cfg.max_object_offset_m + 1e-9
        vol = float(np.prod(o.size))
        assert (o.size_class == "large") == (vol >= 1.0)
        assert o.center[2] == pytest.approx(o.size[2] / 2)


def test_trajectory_never_crosses_a_building(tiny_dir, tiny_truth):
    cap = read_capture(tiny_dir)
    step_pos = cap.poses[::SIM_PRESETS["tiny"].n_cameras, :2]
    for p, q in zip(step_pos[:-1], step_pos[1:]):
        assert not segment_hits_obstacle(tiny_truth, p, q)
    for s in tiny_truth["starts"]:
        assert not segment_hits_obstacle(tiny_truth, s[:2], np.asarray(s[:2]) + 1e-3)

    cfg = SIM_PRESETS["campus"]
    world, traj = build_world(cfg), build_trajectory(cfg)
    xy = traj.positions[:, :2]
    assert not segments_hit_boxes(xy[:-1], xy[1:], world.boxes).any()
    gaps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert gaps.max() <= cfg.step_m + 2 * cfg.wander_m + 1e-9
    # the route revisits places (loops): many steps pass within a metre of an earlier, non-adjacent step
    from scipy.spatial import cKDTree

    pairs = cKDTree(traj.centreline).query_pairs(0.5, output_type="ndarray")
    assert (np.abs(pairs[:, 0] - pairs[:, 1]) > 50).sum() > 100


def test_simulation_is_deterministic():
    enc = HashEncoder()
    cfg = SIM_PRESETS["tiny"]
    a, ta = simulate(cfg, enc)
    b, tb = simulate(cfg, enc)
    assert np.array_equal(a.poses, b.poses) and np.array_equal(a.embeddings, b.embeddings) and ta == tb
    c, tc = simulate(cfg, enc, seed=1)
    assert tc["seed"] == 1 and tc["objects"] != ta["objects"]
    assert not np.allclose(a.embeddings, c.embeddings)


# ---------------------------------------------------------------------------- semantic camera


def test_occluded_object_contributes_nothing():
    enc = HashEncoder()
    cfg = replace(SIM_PRESETS["tiny"], noise=0.0)
    target = _obj(0, "vending_machine", 10.0, 0.0)
    wall = [[4.0, -3.0, 6.0, 3.0]]
    pos, yaw = np.array([[0.0, 0.0, 1.2]]), np.array([0.0])

    blocked = SemanticCamera(_world([target], wall), cfg, enc)
    assert blocked.object_weights(pos, yaw)[0, 0] == 0.0
    without = SemanticCamera(_world([], wall), cfg, enc)
    assert np.allclose(blocked.render(pos, yaw), without.render(pos, yaw), atol=1e-7)

    open_view = SemanticCamera(_world([target]), cfg, enc)  # control: no wall, the object counts
    assert open_view.object_weights(pos, yaw)[0, 0] > 0.1
    e = open_view.render(pos, yaw)[0]
    desc = enc.embed_text([target.description])[0]
    assert float(e @ desc) > float(without.render(pos, yaw)[0] @ desc) + 0.1


def test_visibility_geometry():
    enc = HashEncoder()
    cfg = replace(SIM_PRESETS["tiny"], noise=0.0)
    cam = SemanticCamera(_world([_obj(0, "statue", 10.0, 0.0)]), cfg, enc)
    pos = np.zeros((5, 3))
    pos[:, 2] = 1.2
    yaws = np.array([0.0, np.pi, np.pi / 2, 0.0, 0.0])
    pos[3, 0] = -40.0  # 50 m away: beyond max_range
    pos[4, 0] = 5.0  # closer: heavier
    w = cam.object_weights(pos, yaws)[:, 0]
    assert w[0] > 0 and w[1] == 0 and w[2] == 0 and w[3] == 0
    assert w[4] > w[0]
    # facing a building close by, the facade enters the background
    wall = SemanticCamera(_world([], [[3.0, -20.0, 5.0, 20.0]]), cfg, enc)
    ground, facade, frac = wall.background(np.array([[0.0, 0.0, 1.2], [0.0, 0.0, 1.2]]), np.array([0.0, np.pi]))
    assert facade[0] >= 0 and frac[0] > 0.3 and facade[1] == -1 and frac[1] == 0.0


def test_close_up_view_matches_its_object_best(minilm):
    cfg = replace(SIM_PRESETS["tiny"], noise=0.0)
    objs = [_obj(0, "fire_extinguisher", 2.0, 0.0), _obj(1, "bench", 0.0, 8.0),
            _obj(2, "statue", -9.0, 0.0), _obj(3, "ice_cream_cart", 0.0, -9.0)]
    cam = SemanticCamera(_world(objs), cfg, minilm)
    all_desc = [c.description for c in CATALOGUE]
    D = minilm.embed_text(all_desc)  # [K, 384]
    for o in objs:
        d = o.center[:2]
        yaw = math.atan2(d[1], d[0])
        start = d - 1.8 * d / np.linalg.norm(d)  # 1.8 m in front of the object, facing it
        e = cam.render(np.array([[start[0], start[1], 1.2]]), np.array([yaw]))[0]
        assert all_desc[int(np.argmax(D @ e))] == o.description, o.name


# ---------------------------------------------------------------------------- catalogue


def test_catalogue_queries_differ_from_descriptions():
    assert len(CATALOGUE) >= 50 and len(LARGE_CATEGORIES) >= 20 and len(SMALL_CATEGORIES) >= 20
    names = [c.name for c in CATALOGUE]
    assert len(set(names)) == len(names)
    assert len({c.description for c in CATALOGUE}) == len(CATALOGUE)
    norm = lambda s: " ".join(s.lower().replace(",", " ").split())  # noqa: E731
    for c in CATALOGUE:
        assert len(c.queries) >= 2 and len(set(c.queries)) == len(c.queries)
        for q in c.queries:
            assert norm(q) != norm(c.description), c.name
            assert norm(q) not in (norm(c.description).removeprefix("a "), norm(c.description).removeprefix("an "))
        assert c.size_class == ("large" if c.volume >= 1.0 else "small"), c.name
        assert c.size[0] >= c.size[1] > 0 and c.size[2] > 0


def test_config_validation():
    with pytest.raises(ConfigError, match="n_buildings"):
        replace(SIM_PRESETS["tiny"], n_buildings=10)
    with pytest.raises(ConfigError, match="step_m"):
        replace(SIM_PRESETS["tiny"], step_m=0.0)
    with pytest.raises(ConfigError, match="success_radius_m"):
        replace(SIM_PRESETS["tiny"], success_radius_m=2.0)
    with pytest.raises(ConfigError, match="n_small"):
        replace(SIM_PRESETS["tiny"], n_small=len(SMALL_CATEGORIES) + 1)
    with pytest.raises(ConfigError, match="size_m"):
        replace(SIM_PRESETS["tiny"], blocks_per_side=4, n_buildings=15)  # blocks too small for buildings
    with pytest.raises(ConfigError, match="unknown simulator preset"):
        sim_config("huge")
    with pytest.raises(ConfigError, match="unknown SimConfig field"):
        sim_config("tiny", colour="red")
    cfg = sim_config("small", seed=3, noise=0.0)
    assert cfg.seed == 3 and cfg.noise == 0.0 and cfg.site == "sim-small"
    assert isinstance(cfg, SimConfig)


# ---------------------------------------------------------------------------- free space


def _wall_truth(boxes):
    return {"bounds": {"min": [-20.0, -20.0], "max": [30.0, 30.0]},
            "obstacles": [{"min": b[:2], "max": b[2:], "height": 5.0} for b in boxes]}


def test_segment_hits_obstacle():
    t = _wall_truth([[4.0, 0.0, 6.0, 9.0]])
    assert segment_hits_obstacle(t, [0, 5], [10, 5])
    assert not segment_hits_obstacle(t, [0, 10], [10, 10])  # passes above
    assert not segment_hits_obstacle(t, [4, -1], [4, 10])  # slides along the face
    assert not segment_hits_obstacle(t, [0, 5], [3.9, 5])  # stops short
    assert segment_hits_obstacle(t, [5, 5], [5, 6])  # inside


def test_free_space_distance_routes_around_a_wall():
    t = _wall_truth([[4.0, 0.0, 6.0, 9.0]])
    s, g, r = [0.0, 5.0], [10.0, 5.0], 0.5
    d = free_space_distance(t, s, g, r)
    # around the top end: (0,5) -> (4,9) -> (6,9) -> straight towards (10,5), stopping r short
    expect = math.hypot(4, 4) + 2.0 + math.hypot(4, 4) - r
    assert d == pytest.approx(expect, abs=1e-4)
    assert d > math.dist(s, g) - r + 1.0
    grid = free_space_distance(t, s, g, r, cell=0.25)
    assert grid == pytest.approx(d, rel=0.1)
    assert free_space_distance(_wall_truth([]), s, g, r) == pytest.approx(10.0 - r)
    assert free_space_distance(t, s, [0.3, 5.0], r) == 0.0
    with pytest.raises(LampError, match="inside an obstacle"):
        free_space_distance(t, [5.0, 5.0], g, r)
    box = _wall_truth([[8, 3, 12, 4], [8, 6, 12, 7], [8, 3, 9, 7], [11, 3, 12, 7]])  # closed room
    assert free_space_distance(box, s, [10.0, 5.0], 0.4) == math.inf


def test_free_space_distance_on_the_tiny_site(tiny_truth):
    t = tiny_truth
    r = t["success_radius_m"]
    rng = np.random.default_rng(0)
    starts = [np.asarray(s[:2]) for s in t["starts"]]
    for s in starts[:4]:
        for o in rng.choice(t["objects"], 3, replace=False):
            c = np.asarray(o["center"][:2])
            d = free_space_distance(t, s, c, r)
            assert d >= np.linalg.norm(s - c) - r - 1e-9
            assert math.isfinite(d)
            assert free_space_distance(t, s, c, r, cell=0.5) == pytest.approx(d, rel=0.1, abs=1.5)


@pytest.mark.slow
def test_campus_write_and_read(tmp_path, minilm):
    out = write_sim(tmp_path / "campus", preset="campus", seed=0)
    cap = read_capture(out, require_embeddings=True)
    truth = json.loads((out / "truth.json").read_text())
    assert len(cap) >= 50_000 and cap.embeddings.shape == (len(cap), 384)
    assert len(truth["objects"]) >= 40
    assert sum(o["size_class"] == "small" for o in truth["objects"]) == len(truth["objects"]) // 2
    step_pos = cap.poses[::SIM_PRESETS["campus"].n_cameras, :2]
    boxes = np.array([[*o["min"], *o["max"]] for o in truth["obstacles"]])
    assert not segments_hit_boxes(step_pos[:-1], step_pos[1:], boxes).any()

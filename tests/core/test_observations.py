"""Per-object observations (lamp_core.observations): the simulated camera's optional output,
and the grid baseline that splats them at their ranges (GridMap.build_observed)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from lamp_core.baselines import GridConfig, GridMap, Router
from lamp_core.capture import Capture, read_capture, write_capture
from lamp_core.errors import LampError
from lamp_core.geometry import camera_quat_from_yaw
from lamp_core.graph import build_graph
from lamp_core.observations import OBSERVATIONS_FILE, read_observations, write_observations
from lamp_core.sim import CATALOGUE, SemanticCamera, SimObject, World, sim_config
from test_sim import HashEncoder  # deterministic random unit vectors per text


OBJ_XY = (20.25, 12.25)


@pytest.fixture(scope="module")
def scene():
    cat = next(c for c in CATALOGUE if c.name == "fire_hydrant")
    obj = SimObject(id="o0", name=cat.name, size_class=cat.size_class, center=np.array([*OBJ_XY, cat.size[2] / 2]),
                    size=np.array(cat.size), description=cat.description, queries=cat.queries)
    world = World(bounds_min=np.zeros(2), bounds_max=np.full(2, 40.0), boxes=np.zeros((0, 4)), heights=np.zeros(0),
                  facades=[], objects=[obj])
    cfg = replace(sim_config("tiny", 0), noise=0.0)
    enc = HashEncoder()
    xs = np.arange(2.0, 39.0, 1.0)
    pos = np.stack([xs, np.full(len(xs), 1.5), np.full(len(xs), cfg.camera_height_m)], 1)  # a drive along y = 1.5
    yaws = np.full(len(xs), math.pi / 2)  # every camera looks north, towards the object's row
    cam = SemanticCamera(world, cfg, enc)
    batches: list = []
    emb = cam.render(pos, yaws, np.random.default_rng(0), observations=batches)
    obs = cam.observations_of(batches)
    quats = camera_quat_from_yaw(yaws, np.full(len(xs), math.radians(cfg.camera_pitch_deg)))
    poses = np.concatenate([pos, quats], 1)
    graph = build_graph(poses, np.arange(len(xs)))
    return {"pos": pos, "yaws": yaws, "emb": emb, "obs": obs, "poses": poses, "router": Router(graph),
            "desc": enc.embed_text([cat.description])[0], "render": cam.render(pos, yaws, np.random.default_rng(0))}


def test_observations_put_the_object_at_its_bearing_and_range(scene):
    obs = scene["obs"]
    assert len(obs.camera) > 5 and obs.num_cameras == len(scene["pos"])
    pts = obs.points(scene["pos"], scene["yaws"])
    assert np.allclose(pts, OBJ_XY, atol=1e-4)
    assert np.allclose(obs.items[obs.item], scene["desc"], atol=1e-6)
    # Asking for observations changes nothing in the image-level embeddings.
    assert np.array_equal(scene["emb"], scene["render"])


def test_per_object_grid_splats_at_the_range_not_at_the_camera(scene):
    cfg = GridConfig(cell_m=1.0, range_m=20.0, hfov_deg=90.0)
    lo, hi = np.zeros(2), np.full(2, 40.0)
    g = GridMap.build_observed(scene["pos"], scene["yaws"], scene["obs"], lo, hi, scene["router"], cfg, precision="fp32")
    z = scene["desc"]
    sims = g.emb @ z
    obj_cell = int(math.floor(OBJ_XY[1])) * g.shape[1] + int(math.floor(OBJ_XY[0]))
    k = int(np.flatnonzero(g.cells == obj_cell)[0])
    assert int(g.cells[np.argmax(sims)]) == obj_cell  # the best cell is the object's
    assert sims[k] > 0.9
    # The cells just ahead of the cameras (y in [2, 4]) hold background only: nowhere near the object.
    cam_row = (g.centres[:, 1] > 2.0) & (g.centres[:, 1] < 4.0)
    assert cam_row.any() and sims[cam_row].max() < 0.5
    # The image-level splat of the same cameras cannot say where the object was: its best cell is not the object's.
    img = GridMap.build(scene["pos"], scene["yaws"], scene["emb"], lo, hi, scene["router"], cfg, precision="fp32")
    best = img.centres[int(np.argmax(img.emb @ z))]
    assert np.hypot(*(best - np.array(OBJ_XY))) > 1.0
    # Charged like the image-level grid: fp16 vectors + an int32 index a cell.
    g16 = GridMap.build_observed(scene["pos"], scene["yaws"], scene["obs"], lo, hi, scene["router"], cfg)
    assert g16.cell_bytes() == g16.dim * 2 + 4
    assert g16.bytes_at_rest() == g16.n_cells * (g16.dim * 2 + 4) + 32 + g16._graph_bytes


def test_capture_loads_without_the_optional_file(scene, tmp_path):
    n = len(scene["poses"])
    cap = Capture(site="s", level="L1", encoder="test:hash", poses=scene["poses"], ids=[f"p{i}" for i in range(n)],
                  embeddings=scene["emb"], trajectory_step=np.arange(n), embedding_dim=64)
    d = write_capture(cap, tmp_path / "cap")
    assert read_observations(d) is None
    assert len(read_capture(d)) == n
    write_observations(scene["obs"], d)
    assert (d / OBSERVATIONS_FILE).is_file() and len(read_capture(d)) == n
    back = read_observations(d)
    assert np.array_equal(back.camera, scene["obs"].camera) and np.array_equal(back.items, scene["obs"].items)
    assert np.allclose(back.points(scene["pos"], scene["yaws"]), OBJ_XY, atol=1e-4)


def test_bad_observations_are_refused(scene, tmp_path):
    (tmp_path / OBSERVATIONS_FILE).write_bytes(b"not an npz")
    with pytest.raises(LampError, match="observations"):
        read_observations(tmp_path)
    o = scene["obs"]
    with pytest.raises(LampError, match="indices"):
        replace(o, item=o.item + len(o.items))


def test_bench_has_the_per_object_grid_rows_and_the_flags():
    import argparse

    from lamp_core.bench.cli import add_bench_subparser
    from lamp_core.bench.config import BENCH_PRESETS, OBJECT_GRID, default_variants

    preset = BENCH_PRESETS["tiny"]
    rows = [v for v in default_variants(preset) if v.name.startswith(OBJECT_GRID)]
    assert {v.group for v in rows} == {"main", "sizes"} and all(v.baseline["observe"] == "objects" for v in rows)
    assert {v.baseline["cell_m"] for v in rows if v.group == "main"} == {"memory", preset.grid_dense_cell_m}
    image = [v for v in default_variants(preset) if v.kind == "grid" and "observe" not in v.baseline]
    assert len(image) == len(rows)  # the image-level splat keeps its own rows
    assert not any(v.name.startswith(OBJECT_GRID) for v in default_variants(replace(preset, object_grid=False)))
    p = argparse.ArgumentParser()
    add_bench_subparser(p.add_subparsers())
    a = p.parse_args(["bench", "paper", "--vocabulary", "heldout", "--no-object-grid"])
    assert a.vocabulary == "heldout" and a.no_object_grid
    with pytest.raises(SystemExit):
        p.parse_args(["bench", "paper", "--vocabulary", "other"])

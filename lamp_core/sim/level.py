"""One simulated level: drive the world, render the semantic camera, write down the truth
(:func:`simulate`), and the floor plan of that world (:func:`world_floorplan`)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from ..encoders import MINILM_ID, get_encoder
from ..capture import Capture
from ..errors import ConfigError
from ..floorplan import plan_from_boxes
from ..observations import Observations
from .camera import SemanticCamera
from .config import SimConfig
from .trajectory import build_trajectory, camera_rig
from .truth import SENSOR_NOTE, truth_dict
from .world import World, _rng_streams, build_world


def simulate(cfg: SimConfig, encoder=None, *, seed: int | None = None,
             world: World | None = None) -> tuple[Capture, dict[str, Any]]:
    """Simulate ``cfg`` (with ``seed`` overriding ``cfg.seed`` when given); ``world``: drive
    this world instead of the one ``cfg`` lays out (the multi-level ``building`` preset).

    Returns the capture (embeddings from the simulated semantic camera, encoder ``encoder.id``;
    default the offline MiniLM) and the ground-truth dict (``lamp-sim-truth/1``).
    """
    cap, truth, _ = simulate_observed(cfg, encoder, seed=seed, world=world, observe=False)
    return cap, truth


def simulate_observed(cfg: SimConfig, encoder=None, *, seed: int | None = None, world: World | None = None,
                      observe: bool = True) -> tuple[Capture, dict[str, Any], Observations | None]:
    """:func:`simulate`, and (``observe``) the per-object observations of the same cameras
    (:class:`lamp_core.observations.Observations`; the capture's embeddings are the same
    either way)."""
    if not isinstance(cfg, SimConfig):
        raise ConfigError(f"simulate needs a SimConfig, got {type(cfg).__name__}; use sim_config(preset)")
    if seed is not None:
        cfg = replace(cfg, seed=seed)
    if encoder is None:
        encoder = get_encoder(MINILM_ID)
    streams = _rng_streams(cfg.seed)
    if world is None:
        world = build_world(cfg, streams["layout"], streams["objects"])
    traj = build_trajectory(cfg, streams["trajectory"])
    poses, steps, yaws = camera_rig(cfg, traj)
    camera = SemanticCamera(world, cfg, encoder)
    batches: list | None = [] if observe else None
    emb = camera.render(poses[:, :3], yaws, streams["noise"], observations=batches)  # [N, d]
    obs = camera.observations_of(batches) if batches is not None else None
    idx = np.sort(streams["trajectory"].choice(len(traj.centreline), size=min(cfg.n_starts, len(traj.centreline)),
                                               replace=False))
    starts = np.concatenate([traj.centreline[idx], np.full((len(idx), 1), cfg.camera_height_m),
                             traj.road_headings[idx, None]], axis=1)  # [n_starts, 4] x, y, z, yaw
    truth = truth_dict(cfg, world, traj, starts, encoder.id)
    stamp = steps.astype(np.float64) * cfg.step_m / cfg.speed_mps
    meta = {"simulated": True, "sensor": SENSOR_NOTE, "preset": cfg.preset, "seed": cfg.seed,
            "sim_config": cfg.to_dict()}
    cap = Capture(site=cfg.site, level=cfg.level, encoder=encoder.id, poses=poses,
                  ids=[f"p{i:06d}" for i in range(len(poses))], embeddings=emb, trajectory_step=steps,
                  stamp=stamp, embedding_dim=int(encoder.dim), meta=meta)
    return cap, truth, obs


FLOORPLAN_RESOLUTION_M = 0.5
"""Cell size (m) of the floor plan the simulator writes next to its capture."""


def world_floorplan(cfg: SimConfig, resolution: float = FLOORPLAN_RESOLUTION_M):
    """The site's floor plan as a Nav2 map would have it, from the simulator's own world (never
    from the evaluation truth): buildings occupied, roads and open blocks free, a one-cell
    unknown margin around the site. The layout is rebuilt from ``cfg.seed``'s streams, so
    it is the world :func:`simulate` drove through."""
    streams = _rng_streams(cfg.seed)
    world = build_world(cfg, streams["layout"], streams["objects"])
    plan = plan_from_boxes(world.bounds_min, world.bounds_max, world.boxes, resolution, margin_m=resolution)
    return replace(plan, source={"format": "simulator", "preset": cfg.preset, "seed": cfg.seed})

"""The ground-truth document (``truth.json``, ``lamp-sim-truth/1``) of a simulated site."""

from __future__ import annotations

from typing import Any

import numpy as np

from .vocabulary import vocabulary_catalogue
from .config import SimConfig
from .trajectory import Trajectory
from .world import World

TRUTH_FORMAT = "lamp-sim-truth/1"
SENSOR_NOTE = "simulated semantic camera (MiniLM text embeddings), not real images"


ABSENT_CATEGORIES = 20
"""Most absent categories written to truth.json (``absent_queries``; two phrasings each)."""


def absent_queries(cfg: SimConfig, world: World, n: int = ABSENT_CATEGORIES) -> list[dict[str, Any]]:
    """Queries for catalogue categories that were **not** placed on this site, phrased like the
    real ones (their query phrasings in ``cfg.vocabulary``; held out, the new categories are
    in the pool too): at most ``n`` categories, picked by a generator of their own (``seed``,
    1) so that no other random stream moves. Each entry is ``{"id", "name", "size_class",
    "queries"}``; a benchmark asks them to see what a map
    answers for something it does not hold."""
    placed = {o.name for o in world.objects}
    pool = [c for c in vocabulary_catalogue(cfg.vocabulary) if c.name not in placed]
    rng = np.random.default_rng([cfg.seed, 1])
    pick = np.sort(rng.choice(len(pool), size=min(n, len(pool)), replace=False)) if pool else []
    return [{"id": f"absent-{i:02d}", "name": pool[j].name, "size_class": pool[j].size_class,
             "queries": list(pool[j].queries)} for i, j in enumerate(pick)]


def truth_dict(cfg: SimConfig, world: World, traj: Trajectory, starts: np.ndarray,
               encoder_id: str) -> dict[str, Any]:
    """The ``lamp-sim-truth/1`` document."""
    return {
        "format": TRUTH_FORMAT, "site": cfg.site, "level": cfg.level, "preset": cfg.preset, "seed": cfg.seed,
        "simulated": True, "sensor": SENSOR_NOTE, "encoder": encoder_id, "vocabulary": cfg.vocabulary,
        "success_radius_m": cfg.success_radius_m,
        "bounds": {"min": world.bounds_min.tolist(), "max": world.bounds_max.tolist()},
        "obstacles": [{"min": b[:2].tolist(), "max": b[2:].tolist(), "height": float(h), "facade": f}
                      for b, h, f in zip(world.boxes, world.heights, world.facades)],
        "objects": [{"id": o.id, "name": o.name, "size_class": o.size_class, "center": o.center.tolist(),
                     "size": o.size.tolist(), "sensor_description": o.description, "queries": list(o.queries)}
                    for o in world.objects],
        "starts": starts.tolist(),
        "absent_queries": absent_queries(cfg, world),
        "roads": [{"a": r[:2].tolist(), "b": r[2:].tolist(), "width": world.road_width_m} for r in world.roads],
        "zones": [{"min": z[:2].tolist(), "max": z[2:].tolist(), "ground": g}
                  for z, g in zip(world.zones, world.zone_grounds)],
        "trajectory": {"steps": int(len(traj.positions)), "length_m": traj.length_m,
                       "cameras_per_step": cfg.n_cameras, "step_m": cfg.step_m},
    }

"""Writing a simulated site to disk, atomically: one level (:func:`write_sim`: a
``lamp-capture/1`` directory with ``truth.json`` and the Nav2 map) or the multi-level
``building`` (:func:`write_building`: one capture per level, the site file, the site truth)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..capture import write_capture
from ..errors import ConfigError
from ..floorplan import plan_from_boxes, write_nav2_map
from ..fsio import replace_dir, staging_dir
from ..observations import write_observations
from .building import SITE_TRUTH_FORMAT, BuildingConfig, simulate_building
from .config import sim_config
from .level import FLOORPLAN_RESOLUTION_M, simulate_observed, world_floorplan


def write_sim(out_dir, preset: str = "tiny", seed: int = 0, cfg_overrides: dict[str, Any] | None = None,
              encoder=None, *, observations: bool = False) -> Path:
    """Simulate a preset and write the capture directory with ``truth.json`` inside (atomically).
    ``observations``: also write the per-object observations (``observations.npz``,
    :mod:`lamp_core.observations`; optional, the default build ignores it).

    ``building`` (several levels) writes one capture per level plus the site file instead
    (:func:`lamp_core.sim.write.write_building`)."""
    if preset == "building":
        if (cfg_overrides or {}).get("vocabulary", "tuning") != "tuning":
            raise ConfigError("vocabulary 'heldout' is written for the outdoor presets' catalogue; the "
                              "building's indoor catalogue has the tuning phrasings only", pointer="vocabulary")
        return write_building(out_dir, seed=seed, encoder=encoder, cfg_overrides=cfg_overrides)
    cfg = sim_config(preset, seed, **(cfg_overrides or {}))
    cap, truth, obs = simulate_observed(cfg, encoder, observe=observations)
    out = Path(out_dir)
    with staging_dir(out) as tmp_parent:
        tmp = write_capture(cap, tmp_parent / "capture")
        if obs is not None:
            write_observations(obs, tmp)
        (tmp / "truth.json").write_text(json.dumps(truth, indent=1))
        write_nav2_map(world_floorplan(cfg), tmp)  # map.yaml + map.pgm, as a real site's Nav2 map
        replace_dir(tmp, out)
    return out


def write_building(out_dir, seed: int = 0, encoder=None, *, bcfg: BuildingConfig | None = None,
                   cfg_overrides: dict[str, Any] | None = None) -> Path:
    """Write the building (one capture per level, the site file, the site truth), atomically."""
    import yaml


    captures, truths, site = simulate_building(seed, encoder, bcfg=bcfg, cfg_overrides=cfg_overrides)
    out = Path(out_dir)
    with staging_dir(out) as tmp_parent:
        tmp = tmp_parent / "building"
        tmp.mkdir()
        objects = []
        for lv, cap in captures.items():
            truth, world = truths[lv]
            d = write_capture(cap, tmp / lv)
            (d / "truth.json").write_text(json.dumps(truth, indent=1))
            r = FLOORPLAN_RESOLUTION_M
            write_nav2_map(plan_from_boxes(world.bounds_min, world.bounds_max, world.boxes, r, margin_m=r), d)
            objects += [{**o, "level": lv} for o in truth["objects"]]
        (tmp / "site.yaml").write_text(
            "# lamp-site/1 written by `lamp sim --preset building` (a simulated sensor, not real images)\n"
            + yaml.safe_dump(site, sort_keys=False))
        site_truth = {"format": SITE_TRUTH_FORMAT, "site": site["site"], "seed": seed, "simulated": True,
                      "success_radius_m": next(iter(truths.values()))[0]["success_radius_m"],
                      "levels": {lv: {"elevation": site["levels"][lv]["elevation"], "truth": f"{lv}/truth.json"}
                                 for lv in captures},
                      "lifts": site["lifts"], "stairs": site["stairs"], "objects": objects}
        (tmp / "truth.json").write_text(json.dumps(site_truth, indent=1))
        replace_dir(tmp, out)
    return out

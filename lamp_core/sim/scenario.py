"""Update scenarios: a site captured once, then driven again after it grew or changed.

``lamp sim --scenario extend|change`` writes, deterministically from the seed::

    OUT/original/   the first capture (lamp-capture/1) with truth.json (the site *before*)
                    and the Nav2 map of the site
    OUT/update/     the second drive, a capture of its own, with truth.json (the site *after*)
    OUT/scenario.json   what changed (``lamp-sim-scenario/1``)

- **extend**: the first drive covers the west part of the grid of roads (``old_fraction`` of the
  block columns) and the ring road; the second drive covers the east part (its own lawnmower
  over the remaining columns). They meet on the shared road and the ring, so the bounding box of
  the first drive already spans the site (a wing opens inside the campus). The world does not
  change. Every object of the truth says what each drive saw of it where it stands in that truth
  (``seen_before``, ``seen_after``: its largest mixture weight in any camera of the first and
  the second drive) and, for extend, its ``area``:
  ``new`` (the first drive never saw it: weight below ``seen_weight``), ``old`` (the second
  drive never saw it) or ``both``.
- **change**: the first drive is the preset's usual full route; the second revisits the
  south-west corner (``revisit_fraction`` of the blocks each way) after ``moved`` objects were
  moved (at least ``min_move_m``), ``removed`` removed and ``added`` categories placed there.
  Changed objects are chosen among those the second drive re-observes: at least
  ``min_coverage`` of the mixture weight the first drive's cameras put on the old place (and
  the first drive's would put on the new place) comes from cameras within ``overlap_m`` of the
  second drive. A change the second drive cannot see (it was seen from a road nobody drove
  again) is not a change any map could learn from it, so it is not drawn. ``truth.json`` of
  ``update/`` holds the site after the change: moved objects at their new ``center``, with
  ``previous_center``; removed objects are gone (listed in ``scenario.json`` with their
  queries); every object says ``change``: ``moved``, ``added`` or ``none``.
- **repeated** (:func:`write_repeated`, for ``benchmarks/bench_update.py``): the extend scenario's
  two drives, then change revisits of each corner in turn, each change drawn on the site as the
  previous drive left it (``OUT/original``, ``OUT/step1`` … ``OUT/stepN``).

The sensor is the simulator's semantic camera (a simulated sensor, not real images).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from ..capture import Capture, write_capture
from ..config import require
from ..encoders import MINILM_ID, get_encoder
from ..errors import ConfigError, LampError
from ..floorplan import write_nav2_map
from ..fsio import replace_dir, staging_dir
from .camera import SemanticCamera
from .catalogue import CATALOGUE, Category
from .config import OBJECT_CLEARANCE_M, SimConfig, sim_config
from .level import world_floorplan
from .trajectory import Trajectory, build_trajectory, camera_rig, route_waypoints
from .truth import SENSOR_NOTE, truth_dict
from .world import SimObject, World, _boxes_overlap, _place_objects, _rng_streams, build_world

SCENARIO_FORMAT = "lamp-sim-scenario/1"
SCENARIOS = ("extend", "change")


@dataclass(frozen=True)
class ScenarioConfig:
    """What the second drive of an update scenario does."""

    kind: str = "extend"
    """``extend`` (a new area) or ``change`` (a revisit after objects moved, went or came)."""
    old_fraction: float = 0.6
    """extend: share of the block columns (from the west) the first drive covers."""
    revisit_fraction: float = 0.5
    """change: share of the blocks each way (from the south-west corner) the second drive revisits."""
    moved: int = 4
    """change: objects moved within the revisited part."""
    removed: int = 3
    """change: objects removed from it."""
    added: int = 3
    """change: categories not on the site placed in it."""
    min_move_m: float = 24.0
    """change: least distance (m) between a moved object's old and new place (3 success radii)."""
    seen_weight: float = 0.05
    """A drive *saw* an object when some camera's mixture weight on it exceeds this."""
    overlap_m: float = 3.0
    """change: a first-drive camera is re-observed when the second drive passed within this (m)."""
    min_coverage: float = 0.9
    """change: least share of the first drive's view weight on a changed place that is re-observed."""

    def __post_init__(self) -> None:
        c = "ScenarioConfig"
        require(self.kind in SCENARIOS, c, "kind", self.kind, f"must be one of {SCENARIOS}")
        for f in ("old_fraction", "revisit_fraction", "min_coverage"):
            v = getattr(self, f)
            require(isinstance(v, (int, float)) and 0 < v <= 1, c, f, v, "must be in (0, 1]")
        for f in ("moved", "removed", "added"):
            v = getattr(self, f)
            require(isinstance(v, int) and not isinstance(v, bool) and v >= 0, c, f, v, "must be an integer >= 0")
        for f in ("min_move_m", "seen_weight", "overlap_m"):
            v = getattr(self, f)
            require(isinstance(v, (int, float)) and v > 0, c, f, v, "must be a number > 0")


def grid_route(xs: list[float], ys: list[float]) -> np.ndarray:
    """``[W, 2]`` corners of a lawnmower over the roads of the sub-grid ``xs`` × ``ys`` (road
    centreline coordinates, ascending): the east-west roads, then the north-south ones, then back
    to ``(xs[0], ys[0])``. Every leg runs along a road of the sub-grid."""
    wps = [(xs[0], ys[0])]
    x_to = xs[0]
    forward = True
    for j, y in enumerate(ys):
        x_to = xs[-1] if forward else xs[0]
        wps.append((x_to, y))
        if j < len(ys) - 1:
            wps.append((x_to, ys[j + 1]))
        forward = not forward
    cols = list(xs[::-1]) if x_to == xs[-1] else list(xs)
    y = ys[-1]
    for i, x in enumerate(cols):
        y = ys[0] if y == ys[-1] else ys[-1]
        wps.append((x, y))
        if i < len(cols) - 1:
            wps.append((cols[i + 1], y))
    wps += [(cols[-1], ys[0]), (xs[0], ys[0])]
    arr = np.array(wps, dtype=np.float64)
    keep = np.r_[True, np.any(np.abs(np.diff(arr, axis=0)) > 1e-9, axis=1)]
    return arr[keep]


def ring_route(p: list[float]) -> np.ndarray:
    """``[5, 2]`` the perimeter roads, from and back to ``(p[0], p[0])``."""
    a, b = p[0], p[-1]
    return np.array([(a, a), (b, a), (b, b), (a, b), (a, a)], dtype=np.float64)


def _drive(cfg: SimConfig, world: World, encoder, waypoints: np.ndarray, rng: np.random.Generator,
           noise: np.random.Generator) -> tuple[Capture, Trajectory, np.ndarray]:
    traj = build_trajectory(cfg, rng, waypoints=waypoints)
    poses, steps, yaws = camera_rig(cfg, traj)
    emb = SemanticCamera(world, cfg, encoder).render(poses[:, :3], yaws, noise)
    meta = {"simulated": True, "sensor": SENSOR_NOTE, "preset": cfg.preset, "seed": cfg.seed,
            "sim_config": cfg.to_dict()}
    cap = Capture(site=cfg.site, level=cfg.level, encoder=encoder.id, poses=poses,
                  ids=[f"p{i:06d}" for i in range(len(poses))], embeddings=emb, trajectory_step=steps,
                  stamp=steps.astype(np.float64) * cfg.step_m / cfg.speed_mps, embedding_dim=int(encoder.dim),
                  meta=meta)
    return cap, traj, yaws


@dataclass(frozen=True)
class _Views:
    """Camera poses of several drives together (all that the view-weight helpers read of a capture)."""

    poses: np.ndarray

    def __len__(self) -> int:
        return len(self.poses)


def _weights(world: World, cfg: SimConfig, encoder, cap: Capture | _Views, yaws: np.ndarray,
             objects: list[SimObject]) -> np.ndarray:
    """``[N, O]`` mixture weight of ``objects`` (placed in ``world``'s buildings) in each camera."""
    probe = replace(world, objects=list(objects))
    cam = SemanticCamera(probe, cfg, encoder)
    out = np.zeros((len(cap), len(objects)))
    for a in range(0, len(cap), 4096):
        out[a:a + 4096] = cam.object_weights(cap.poses[a:a + 4096, :3], yaws[a:a + 4096])
    return out


def _starts(cfg: SimConfig, traj: Trajectory, rng: np.random.Generator) -> np.ndarray:
    idx = np.sort(rng.choice(len(traj.centreline), size=min(cfg.n_starts, len(traj.centreline)), replace=False))
    return np.concatenate([traj.centreline[idx], np.full((len(idx), 1), cfg.camera_height_m),
                           traj.road_headings[idx, None]], axis=1)


def _obj_dict(o: SimObject) -> dict[str, Any]:
    return {"id": o.id, "name": o.name, "size_class": o.size_class, "center": o.center.tolist(),
            "queries": list(o.queries)}


def simulate_scenario(cfg: SimConfig, scfg: ScenarioConfig, encoder=None, fresh: bool = False) -> dict[str, Any]:
    """Both drives of the scenario: ``{"original": (capture, truth), "update": (capture, truth),
    "scenario": dict}`` (see the module docstring); with ``fresh`` also ``"fresh"``
    (:func:`_fresh_drive` on the site after)."""
    encoder = encoder or get_encoder(MINILM_ID)
    streams = _rng_streams(cfg.seed)
    world = build_world(cfg, streams["layout"], streams["objects"])
    second = {n: np.random.default_rng(s) for n, s in
              zip(("trajectory", "noise", "change"), np.random.SeedSequence([cfg.seed, 27]).spawn(3))}
    p = [float(v) for v in cfg.road_lines]
    k = len(p) - 1
    if scfg.kind == "extend":
        m = int(np.clip(round(scfg.old_fraction * k), 1, k - 1))
        old_route = np.concatenate([grid_route(p[: m + 1], p), ring_route(p)[1:]])
        new_route = grid_route(p[m:], p)
    else:
        a = int(np.clip(round(scfg.revisit_fraction * k), 1, k))
        old_route = route_waypoints(cfg)
        new_route = grid_route(p[: a + 1], p[: a + 1])
    cap0, traj0, yaw0 = _drive(cfg, world, encoder, old_route, streams["trajectory"], streams["noise"])
    starts = _starts(cfg, traj0, streams["trajectory"])
    after = world
    info: dict[str, Any] = {"format": SCENARIO_FORMAT, "kind": scfg.kind, "preset": cfg.preset, "seed": cfg.seed,
                            "simulated": True, "sensor": SENSOR_NOTE, "config": scfg.__dict__.copy(),
                            "routes": {"original": old_route.tolist(), "update": new_route.tolist()}}
    if scfg.kind == "change":
        traj1 = build_trajectory(cfg, np.random.default_rng(0), waypoints=new_route)  # geometry only
        after, changes = _change_world(cfg, scfg, world, encoder, cap0, yaw0, traj1, second["change"])
        info["changes"] = changes
    cap1, traj1, yaw1 = _drive(cfg, after, encoder, new_route, second["trajectory"], second["noise"])
    cap1.meta["stamp_offset_s"] = float(cap0.stamp[-1] + cfg.step_m / cfg.speed_mps)
    cap1.stamp = cap1.stamp + cap1.meta["stamp_offset_s"]
    t0 = truth_dict(cfg, world, traj0, starts, encoder.id)
    t1 = truth_dict(cfg, after, traj1, starts, encoder.id)
    moved = {c["id"]: c for c in info.get("changes", {}).get("moved", [])}
    added = {c["id"] for c in info.get("changes", {}).get("added", [])}
    for truth, label, w in ((t0, "before", world), (t1, "after", after)):
        w0 = _weights(w, cfg, encoder, cap0, yaw0, w.objects).max(0)
        w1 = _weights(w, cfg, encoder, cap1, yaw1, w.objects).max(0)
        seen = {o.id: (float(a), float(b)) for o, a, b in zip(w.objects, w0, w1)}
        truth["scenario"] = {"kind": scfg.kind, "when": label}
        for o in truth["objects"]:
            b, a = seen[o["id"]]
            o["seen_before"], o["seen_after"] = round(b, 4), round(a, 4)
            if scfg.kind == "extend":
                o["area"] = "new" if b < scfg.seen_weight else ("old" if a < scfg.seen_weight else "both")
            elif label == "after":
                o["change"] = "moved" if o["id"] in moved else ("added" if o["id"] in added else "none")
                if o["id"] in moved:
                    o["previous_center"] = moved[o["id"]]["from"]
    if scfg.kind == "extend":
        info["areas"] = {a: sum(o["area"] == a for o in t1["objects"]) for a in ("old", "new", "both")}
    out = {"original": (cap0, t0), "update": (cap1, t1), "scenario": info}
    if fresh:
        out["fresh"] = _fresh_drive(cfg, after, encoder, starts, scfg.kind)
    return out


def _fresh_drive(cfg: SimConfig, world: World, encoder, starts: np.ndarray, kind: str) -> tuple[Capture, dict]:
    """The preset's full route driven anew in ``world`` (the site as the scenario's last drive left
    it; own random streams ``SeedSequence([seed, 27, 100])``): what a fleet that re-captured the
    whole level would build from (a reference for the benchmark, never given to an update)."""
    rng = {n: np.random.default_rng(s) for n, s in
           zip(("trajectory", "noise"), np.random.SeedSequence([cfg.seed, 27, 100]).spawn(2))}
    cap, traj, _ = _drive(cfg, world, encoder, route_waypoints(cfg), rng["trajectory"], rng["noise"])
    truth = truth_dict(cfg, world, traj, starts, encoder.id)
    truth["scenario"] = {"kind": kind, "when": "fresh"}
    return cap, truth


def _change_world(cfg: SimConfig, scfg: ScenarioConfig, world: World, encoder, cap0: Capture | _Views,
                  yaw0: np.ndarray, traj1: Trajectory, rng: np.random.Generator,
                  taken_names: set[str] | None = None) -> tuple[World, dict[str, Any]]:
    """The world after the change and what changed (objects the second drive re-observes). Added
    categories are drawn among those not on the site and not in ``taken_names``."""
    near = cKDTree(traj1.positions[:, :2]).query(cap0.poses[:, :2], distance_upper_bound=scfg.overlap_m)[0]
    revisited = np.isfinite(near)  # [N] first-drive cameras the second drive came back to

    def coverage(objs: list[SimObject]) -> np.ndarray:
        w = _weights(world, cfg, encoder, cap0, yaw0, objs)  # [N, O]
        tot = w.sum(0)
        return np.where(tot > 0, w[revisited].sum(0) / np.maximum(tot, 1e-12), 0.0)

    road = cKDTree(traj1.centreline)
    beside = [o for o in world.objects if road.query(o.center[:2])[0] <= cfg.max_object_offset_m + 0.5]
    cov = coverage(beside) if beside else np.zeros(0)
    eligible = [o for o, c in zip(beside, cov) if c >= scfg.min_coverage]
    order = rng.permutation(len(eligible))
    pick = [eligible[i] for i in order]
    n_move = min(scfg.moved, len(pick))
    n_rem = min(scfg.removed, len(pick) - n_move)
    to_move, to_remove = pick[:n_move], pick[n_move:n_move + n_rem]
    keep = [o for o in world.objects if o not in to_remove and o not in to_move]
    placed: list[SimObject] = list(keep)
    moved_out: list[dict[str, Any]] = []
    for o in to_move:
        sx, sy, h = (float(v) for v in o.size)
        cat = Category(o.name, o.size_class, (max(sx, sy), min(sx, sy), h), o.description, tuple(o.queries))
        new = _relocate(cfg, scfg, world, encoder, cap0, yaw0, revisited, road, o, placed, rng, cat,
                        away_from=o.center)
        if new is None:  # nowhere re-observed to put it: it stays
            placed.append(o)
            continue
        placed.append(new)
        moved_out.append({**_obj_dict(new), "from": o.center.tolist(), "to": new.center.tolist()})
    names = {o.name for o in world.objects} | set(taken_names or ())
    pool = [c for c in CATALOGUE if c.name not in names]
    added_out: list[dict[str, Any]] = []
    for j in rng.permutation(len(pool))[: scfg.added]:
        cat = pool[int(j)]
        proto = SimObject(id=f"obj-add-{len(added_out):02d}", name=cat.name, size_class=cat.size_class,
                          center=np.zeros(3), size=np.zeros(3), description=cat.description, queries=cat.queries)
        new = _relocate(cfg, scfg, world, encoder, cap0, yaw0, revisited, road, proto, placed, rng, cat)
        if new is not None:
            placed.append(new)
            added_out.append(_obj_dict(new))
    after = replace(world, objects=sorted(placed, key=lambda o: o.id))
    changes = {"moved": moved_out, "removed": [_obj_dict(o) for o in to_remove], "added": added_out,
               "eligible": len(eligible), "revisited_cameras": int(revisited.sum())}
    if not moved_out and not to_remove and not added_out:
        raise LampError(f"the change scenario found nothing to change in the revisited part of {cfg.preset!r} "
                        f"seed {cfg.seed}; raise revisit_fraction", code="SIM_PLACEMENT")
    return after, changes


def _relocate(cfg: SimConfig, scfg: ScenarioConfig, world: World, encoder, cap0: Capture | _Views, yaw0: np.ndarray,
              revisited: np.ndarray, road: cKDTree, obj: SimObject, placed: list[SimObject],
              rng: np.random.Generator, cat, away_from: np.ndarray | None = None, tries: int = 60
              ) -> SimObject | None:
    """``obj`` at a new roadside place beside the second drive's roads, clear of ``placed``, at least
    ``min_move_m`` from ``away_from``, whose view weight the second drive re-observes (or None)."""
    cands: list[SimObject] = []
    foot = np.array([o.footprint for o in placed]).reshape(-1, 4)
    for _ in range(tries):
        got = _place_objects(cfg, replace(world, objects=[]), rng, categories=[cat])[0]
        c = got.center
        if road.query(c[:2])[0] > cfg.max_object_offset_m + 0.5:
            continue
        if away_from is not None and np.linalg.norm(c[:2] - away_from[:2]) < scfg.min_move_m:
            continue
        if len(foot) and _boxes_overlap(got.footprint, foot, OBJECT_CLEARANCE_M).any():
            continue
        cands.append(SimObject(id=obj.id, name=obj.name, size_class=obj.size_class, center=c, size=got.size,
                               description=obj.description, queries=obj.queries))
        if len(cands) >= 8:
            break
    if not cands:
        return None
    w = _weights(world, cfg, encoder, cap0, yaw0, cands)
    tot = w.sum(0)
    cov = np.where(tot > 0, w[revisited].sum(0) / np.maximum(tot, 1e-12), 0.0)
    ok = np.flatnonzero((cov >= scfg.min_coverage) & (tot > 0))
    return cands[int(ok[0])] if len(ok) else None


def write_scenario(out_dir, preset: str = "tiny", seed: int = 0, kind: str = "extend",
                   cfg_overrides: dict[str, Any] | None = None, scenario: ScenarioConfig | None = None,
                   encoder=None) -> Path:
    """Write ``original/``, ``update/`` and ``scenario.json`` under ``out_dir`` (atomically)."""
    if preset == "building":
        raise ConfigError("update scenarios are written for the one-level presets, not 'building'",
                          pointer="preset")
    cfg = sim_config(preset, seed, **(cfg_overrides or {}))
    scfg = scenario or ScenarioConfig(kind=kind)
    res = simulate_scenario(cfg, scfg, encoder)
    return _write_drives(out_dir, cfg, [(name, res[name]) for name in ("original", "update")], res["scenario"])


def _write_drives(out_dir, cfg: SimConfig, parts: list[tuple[str, tuple[Capture, dict[str, Any]]]],
                  info: dict[str, Any]) -> Path:
    """Each ``(name, (capture, truth))`` as ``out_dir/name`` with the site's Nav2 map (the buildings
    do not change: one plan for every drive), and ``scenario.json`` (atomically)."""
    plan = world_floorplan(cfg)
    out = Path(out_dir)
    with staging_dir(out) as tmp_parent:
        tmp = tmp_parent / "scenario"
        tmp.mkdir()
        for name, (cap, truth) in parts:
            d = write_capture(cap, tmp / name)
            (d / "truth.json").write_text(json.dumps(truth, indent=1))
            write_nav2_map(plan, d)
        (tmp / "scenario.json").write_text(json.dumps(info, indent=1))
        replace_dir(tmp, out)
    return out


REPEATED_FORMAT = "lamp-sim-repeated/1"
CORNERS = ("sw", "se", "ne", "nw")


def corner_route(p: list[float], a: int, corner: str) -> np.ndarray:
    """The lawnmower (:func:`grid_route`) over the ``a`` × ``a`` blocks at ``corner`` of the grid of
    roads ``p`` (``sw``, ``se``, ``ne``, ``nw``)."""
    k = len(p) - 1
    xs = p[: a + 1] if corner[1] == "w" else p[k - a:]
    ys = p[: a + 1] if corner[0] == "s" else p[k - a:]
    return grid_route(xs, ys)


def simulate_repeated(cfg: SimConfig, scfg: ScenarioConfig, changes: int = 4, encoder=None,
                      fresh: bool = False) -> dict[str, Any]:
    """A site driven ``2 + changes`` times (the repeated-updates scenario).

    - ``original``: the extend scenario's first drive (the west columns and the ring road);
    - step 1: the extend scenario's second drive (the east part; the site does not change), the
      same captures as ``simulate_scenario`` with ``kind="extend"`` and this seed;
    - steps 2 … ``1 + changes``: change revisits, each of the ``revisit_fraction`` corner blocks in
      turn (south-west, south-east, north-east, north-west, …), after ``scfg.moved`` / ``removed`` /
      ``added`` changes drawn by the change scenario's rule (:func:`_change_world`) on the site as the
      previous drive left it, re-observed relative to *all* earlier drives' cameras. Every step has its
      own random streams (``SeedSequence([seed, 27, step])``; step 1 uses the extend scenario's).
      Added categories are never ones the site had at any time.

    Returns ``{"original": (capture, truth), "steps": [(capture, truth), ...], "scenario": dict}``;
    the last truth's objects say ``change`` (``moved`` / ``added`` / ``none`` over the whole sequence)
    and moved ones their ``previous_centers``. With ``fresh`` also ``"fresh"`` (:func:`_fresh_drive`
    on the site as the last drive left it).
    """
    encoder = encoder or get_encoder(MINILM_ID)
    streams = _rng_streams(cfg.seed)
    world = build_world(cfg, streams["layout"], streams["objects"])
    p = [float(v) for v in cfg.road_lines]
    k = len(p) - 1
    m = int(np.clip(round(scfg.old_fraction * k), 1, k - 1))
    a = int(np.clip(round(scfg.revisit_fraction * k), 1, k))
    old_route = np.concatenate([grid_route(p[: m + 1], p), ring_route(p)[1:]])
    cap0, traj0, yaw0 = _drive(cfg, world, encoder, old_route, streams["trajectory"], streams["noise"])
    starts = _starts(cfg, traj0, streams["trajectory"])
    world0 = world
    caps, yaws = [cap0], [yaw0]
    steps: list[tuple[Capture, dict[str, Any]]] = []
    info: dict[str, Any] = {"format": REPEATED_FORMAT, "kind": "repeated", "preset": cfg.preset, "seed": cfg.seed,
                            "simulated": True, "sensor": SENSOR_NOTE, "config": scfg.__dict__.copy(),
                            "changes_per_step": {"moved": scfg.moved, "removed": scfg.removed, "added": scfg.added},
                            "routes": {"original": old_route.tolist()}, "steps": []}
    ever = {o.name for o in world.objects}
    moved_from: dict[str, list[list[float]]] = {}
    added_ids: set[str] = set()
    for j in range(1 + changes):
        key = [cfg.seed, 27] if j == 0 else [cfg.seed, 27, j + 1]
        rng = {n: np.random.default_rng(s) for n, s in
               zip(("trajectory", "noise", "change"), np.random.SeedSequence(key).spawn(3))}
        step: dict[str, Any] = {"step": j + 1}
        if j == 0:
            route = grid_route(p[m:], p)
            step["kind"] = "extend"
        else:
            corner = CORNERS[(j - 1) % len(CORNERS)]
            route = corner_route(p, a, corner)
            geom = build_trajectory(cfg, np.random.default_rng(0), waypoints=route)  # geometry only
            seen = _Views(np.concatenate([c.poses for c in caps]))
            world, ch = _change_world(cfg, scfg, world, encoder, seen, np.concatenate(yaws), geom, rng["change"],
                                      taken_names=ever)
            # Objects get new ids per change (obj-add-NN): renumber added ones so ids stay unique.
            for o in ch["added"]:
                new_id = f"obj-add-s{j + 1}-{o['id'].rsplit('-', 1)[-1]}"
                world = replace(world, objects=[replace(w, id=new_id) if w.id == o["id"] else w
                                                for w in world.objects])
                o["id"] = new_id
                added_ids.add(new_id)
                ever.add(o["name"])
            world = replace(world, objects=sorted(world.objects, key=lambda w: w.id))
            for o in ch["moved"]:
                moved_from.setdefault(o["id"], []).append(o["from"])
            step.update(kind="change", corner=corner, changes=ch)
        cap, traj, yaw = _drive(cfg, world, encoder, route, rng["trajectory"], rng["noise"])
        prev = caps[-1]
        cap.meta["stamp_offset_s"] = float(prev.stamp[-1] + cfg.step_m / cfg.speed_mps)
        cap.stamp = cap.stamp + cap.meta["stamp_offset_s"]
        caps.append(cap)
        yaws.append(yaw)
        truth = truth_dict(cfg, world, traj, starts, encoder.id)
        truth["scenario"] = {"kind": "repeated", "when": f"after step {j + 1}"}
        steps.append((cap, truth))
        info["routes"][f"step{j + 1}"] = route.tolist()
        info["steps"].append(step)
    removed = [o for s in info["steps"] for o in s.get("changes", {}).get("removed", [])]
    final_ids = {o.id for o in world.objects}
    for o in steps[-1][1]["objects"]:
        o["change"] = "added" if o["id"] in added_ids else ("moved" if o["id"] in moved_from else "none")
        if o["id"] in moved_from:
            o["previous_centers"] = moved_from[o["id"]]
    info["final"] = {"removed": [o for o in removed if o["id"] not in final_ids],
                     "moved": sorted(i for i in moved_from if i in final_ids and i not in added_ids),
                     "added": sorted(added_ids & final_ids),
                     "untouched": sum(o["change"] == "none" for o in steps[-1][1]["objects"])}
    t0 = truth_dict(cfg, world0, traj0, starts, encoder.id)
    t0["scenario"] = {"kind": "repeated", "when": "before"}
    out = {"original": (cap0, t0), "steps": steps, "scenario": info}
    if fresh:
        out["fresh"] = _fresh_drive(cfg, world, encoder, starts, "repeated")
    return out


def write_repeated(out_dir, preset: str = "tiny", seed: int = 0, changes: int = 4,
                   scenario: ScenarioConfig | None = None, cfg_overrides: dict[str, Any] | None = None,
                   encoder=None) -> Path:
    """Write ``original/``, ``step1/`` … ``step{1 + changes}/`` (capture + truth.json + Nav2 map each)
    and ``scenario.json`` under ``out_dir`` (atomically); see :func:`simulate_repeated`."""
    if preset == "building":
        raise ConfigError("update scenarios are written for the one-level presets, not 'building'",
                          pointer="preset")
    if not isinstance(changes, int) or isinstance(changes, bool) or changes < 0:
        raise ConfigError(f"changes must be an integer >= 0, got {changes!r}", pointer="changes")
    cfg = sim_config(preset, seed, **(cfg_overrides or {}))
    res = simulate_repeated(cfg, scenario or ScenarioConfig(kind="change"), changes, encoder)
    parts = [("original", res["original"])] + [(f"step{i + 1}", s) for i, s in enumerate(res["steps"])]
    return _write_drives(out_dir, cfg, parts, res["scenario"])


def write_fresh(out_dir, kind: str, preset: str = "tiny", seed: int = 0, scenario: ScenarioConfig | None = None,
                encoder=None) -> Path:
    """Add ``fresh/`` (capture + truth.json + Nav2 map; :func:`_fresh_drive`) to the scenario
    ``out_dir`` written by :func:`write_scenario` (``kind`` change) or :func:`write_repeated`
    (``kind`` repeated; its step count from ``scenario.json``) with the same arguments; refused when
    the site it ends on is not that scenario's last truth."""
    out = Path(out_dir)
    cfg = sim_config(preset, seed)
    scfg = scenario or ScenarioConfig(kind="change")
    if kind == "repeated":
        n = len(json.loads((out / "scenario.json").read_text())["steps"])
        res, last = simulate_repeated(cfg, scfg, n - 1, encoder, fresh=True), f"step{n}"
    elif kind == "change":
        res, last = simulate_scenario(cfg, replace(scfg, kind="change"), encoder, fresh=True), "update"
    else:
        raise ConfigError(f"a fresh drive is for the change and repeated scenarios, not {kind!r}", pointer="kind")
    cap, truth = res["fresh"]
    want = json.loads((out / last / "truth.json").read_text())["objects"]
    if [(o["id"], o["center"]) for o in truth["objects"]] != [(o["id"], o["center"]) for o in want]:
        raise LampError(f"{out}: the fresh drive's site is not {last}'s: other scenario arguments?",
                        code="SIM_PLACEMENT")
    with staging_dir(out / "fresh") as tmp:
        d = write_capture(cap, tmp / "fresh")
        (d / "truth.json").write_text(json.dumps(truth, indent=1))
        write_nav2_map(world_floorplan(cfg), d)
        replace_dir(d, out / "fresh")
    return out / "fresh"

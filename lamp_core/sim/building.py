"""The ``building`` simulator preset: a 3-level indoor site with one lift and one stair core.

**The sensor is simulated** (see :mod:`lamp_core.sim`): every camera's embedding is a mixture
of MiniLM text embeddings of what it would see, not a photo.

Each level is a :mod:`lamp_core.sim` world at indoor scale (the ``building`` entry of
``SIM_PRESETS``: 57 m × 57 m, a grid of 3 m corridors, walled rooms between them — 3 m walls,
some blocks split by a passage — and open halls), with indoor wall, floor and hall
descriptions and objects from :data:`INDOOR_CATALOGUE`. The corridor grid is the same on every
level, so the lift and the stair core line up vertically (Open-RMF: lift waypoints on each
floor are tagged with the lift name and line up). Levels ``L1``, ``L2``, ``L3`` stand at
elevations 0, 4 and 8 m; every pose and object of a level is raised by its elevation.

Objects: per level ``n_large`` large and ``n_small`` small kinds. Of each size class,
``shared_per_pair`` kinds stand on two levels (one kind per pair of levels: L1+L2, L2+L3,
L1+L3) and the rest on one level only, so a query for a shared kind has a right answer on
two floors.

The robot arrives on each level by the lift, drives the corridor grid (the lawnmower route of
:mod:`lamp_core.sim`, which starts and ends at the lift door) and rides the lift to the next
level; the ``stamp`` column runs on across levels (plus the ride).

``write_building(out)`` (:mod:`lamp_core.sim.write`) writes::

    out/site.yaml          lamp-site/1: levels (elevation, capture), the lift, the stairs
    out/truth.json         lamp-sim-site-truth/1: levels and their truth files, lift/stairs
    out/L1/                a lamp-capture/1 directory with truth.json and map.yaml/map.pgm
    out/L2/ ...

``lamp build out --out bundles`` builds every level into ``bundles/<level>`` and writes
``bundles/site.yaml`` naming the bundles.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..encoders import MINILM_ID, get_encoder
from ..config import require, require_int, require_positive
from ..errors import LampError
from .catalogue import CATALOGUE, Category, _c
from .config import SimConfig, sim_config
from .level import simulate
from .world import _rng_streams, build_world

SITE_TRUTH_FORMAT = "lamp-sim-site-truth/1"

_BY_NAME = {c.name: c for c in CATALOGUE}
INDOOR_CATALOGUE: tuple[Category, ...] = (
    # ---- large (>= 1 m^3)
    _c("reception_desk", "large", (2.5, 1.0, 1.1), "a curved wooden reception desk with a computer screen",
       "where do visitors check in", "front desk"),
    _c("sofa", "large", (2.2, 0.9, 0.9), "a grey fabric sofa with cushions",
       "somewhere comfy to sit", "couch"),
    _c("photocopier", "large", (1.2, 0.8, 1.2), "a large office photocopier with paper trays",
       "copy machine", "where can I make copies"),
    _c("bookshelf", "large", (2.0, 0.5, 2.0), "a tall wooden bookshelf full of books",
       "shelves of books", "where are the books kept"),
    _c("refrigerator", "large", (0.9, 0.8, 1.9), "a tall stainless steel refrigerator",
       "fridge", "where can I keep my lunch cold"),
    _c("server_rack", "large", (1.2, 0.8, 2.0), "a black server rack with blinking lights and cables",
       "computer servers", "network equipment cabinet"),
    _c("hospital_bed", "large", (2.2, 1.0, 1.0), "a hospital bed with white sheets and metal side rails",
       "patient bed", "a bed on wheels"),
    _c("grand_piano", "large", (2.0, 1.5, 1.0), "a black grand piano with its lid open",
       "musical instrument with keys", "the piano"),
    _c("pool_table", "large", (2.6, 1.4, 0.8), "a billiards table with green felt and coloured balls",
       "snooker table", "where can I play pool"),
    _c("lockers", "large", (2.0, 0.5, 1.9), "a row of grey metal lockers",
       "where can I store my bag", "staff lockers"),
    _c("aquarium", "large", (1.8, 0.6, 1.5), "a large fish tank with tropical fish and plants",
       "fish tank", "where are the fish"),
    _c("treadmill", "large", (2.0, 0.9, 1.4), "a running treadmill machine",
       "exercise machine for running", "gym equipment"),
    _c("conference_table", "large", (3.0, 1.2, 0.8), "a long conference table surrounded by chairs",
       "meeting table", "where can we hold a meeting"),
    _c("coffee_bar", "large", (2.0, 0.7, 1.1), "a coffee counter with an espresso machine and cups",
       "where can I get a coffee", "espresso station"),
    _c("trophy_cabinet", "large", (1.5, 0.5, 1.8), "a glass display cabinet full of gold trophies",
       "trophy case", "display of awards"),
    _BY_NAME["vending_machine"],
    # ---- small (< 1 m^3)
    _c("printer", "small", (0.5, 0.45, 0.4), "a desktop laser printer with a paper tray",
       "where can I print a document", "printing machine"),
    _c("microwave", "small", (0.5, 0.4, 0.3), "a white microwave oven on a counter",
       "where can I heat up food", "microwave oven"),
    _c("water_cooler", "small", (0.4, 0.4, 1.1), "a water cooler with a blue bottle on top",
       "where can I get water", "drinking water dispenser"),
    _c("office_chair", "small", (0.7, 0.7, 1.1), "a black swivel office chair",
       "a desk chair", "rolling chair"),
    _c("flipchart", "small", (0.7, 0.6, 1.8), "a flipchart easel with a pad of paper",
       "presentation stand", "paper board on a tripod"),
    _c("umbrella_stand", "small", (0.3, 0.3, 0.6), "an umbrella stand holding umbrellas",
       "where do I leave my umbrella", "brolly holder"),
    _c("coat_rack", "small", (0.5, 0.5, 1.8), "a wooden coat rack with jackets hanging",
       "where can I hang my coat", "clothes stand"),
    _c("globe", "small", (0.4, 0.4, 0.5), "a globe of the world on a wooden stand",
       "a model of the earth", "world globe"),
    _c("mop_bucket", "small", (0.5, 0.4, 0.9), "a yellow mop bucket with a mop",
       "cleaning supplies", "janitor's bucket"),
    _c("desk_fan", "small", (0.4, 0.3, 0.5), "an electric desk fan",
       "something to cool the air", "a fan"),
    _BY_NAME["fire_extinguisher"], _BY_NAME["potted_plant"], _BY_NAME["trash_bin"],
    _BY_NAME["first_aid_box"], _BY_NAME["defibrillator"], _BY_NAME["wheelchair"],
)
INDOOR_LARGE = tuple(c for c in INDOOR_CATALOGUE if c.size_class == "large")
INDOOR_SMALL = tuple(c for c in INDOOR_CATALOGUE if c.size_class == "small")

CORRIDOR_FLOOR = "a long corridor with a grey linoleum floor and ceiling lights"
ROOM_FRONT = "a carpeted corridor alcove in front of office doors"
HALLS = ("an open-plan office with rows of desks and monitors", "a waiting area with rows of plastic chairs",
         "a cafeteria with tables and chairs", "a quiet library reading room with carpet")
WALLS = ("a white painted wall with a wooden door", "a glass meeting room wall",
         "a corridor wall with framed pictures", "a beige hospital wall with a handrail",
         "a wall with a noticeboard full of posters", "a grey concrete stairwell wall")


@dataclass(frozen=True)
class BuildingConfig:
    """The multi-level building: its levels, lift, stairs and object plan."""

    levels: tuple[str, ...] = ("L1", "L2", "L3")
    """Level names, bottom first."""
    floor_height_m: float = 4.0
    """Elevation step between consecutive levels (m)."""
    lift_time_s: float = 30.0
    """Seconds of one lift ride (waiting, doors)."""
    lift_travel_s_per_m: float = 1.0
    """Further seconds per metre of elevation change."""
    stair_length_m: float = 10.0
    """Walked length of one flight of stairs between consecutive levels (m)."""
    shared_per_pair: int = 1
    """Kinds of each size class standing on each pair of levels (the rest are on one level)."""

    def __post_init__(self) -> None:
        require(len(self.levels) >= 2 and len(set(self.levels)) == len(self.levels), "BuildingConfig", "levels",
                self.levels, "must be at least two distinct names")
        require_positive(self, "floor_height_m", "stair_length_m")
        require(self.lift_time_s >= 0 and self.lift_travel_s_per_m >= 0, "BuildingConfig", "lift_time_s",
                self.lift_time_s, "lift times must be >= 0")
        require_int(self, "shared_per_pair", lo=0)


def object_plan(cfg: SimConfig, bcfg: BuildingConfig, seed: int) -> dict[str, list[Category]]:
    """Kinds on every level: ``shared_per_pair`` of each size class per pair of levels, the rest
    unique to one level; drawn by a generator of their own (``[seed, 14]``)."""
    rng = np.random.default_rng([seed, 14])
    lv = bcfg.levels
    pairs = [(a, b) for i, a in enumerate(lv) for b in lv[i + 1:]]
    plan: dict[str, list[Category]] = {n: [] for n in lv}
    for pool, per_level in ((INDOOR_LARGE, cfg.n_large), (INDOOR_SMALL, cfg.n_small)):
        n_shared = bcfg.shared_per_pair * len(pairs)
        shared_each = 2 * bcfg.shared_per_pair * len(pairs) // len(lv)
        unique_each = per_level - shared_each
        need = n_shared + unique_each * len(lv)
        require(unique_each >= 0 and need <= len(pool), "BuildingConfig", "shared_per_pair", bcfg.shared_per_pair,
                f"{per_level} kinds per level with {n_shared} shared need {need} kinds; the indoor catalogue "
                f"has {len(pool)}")
        order = [pool[i] for i in rng.permutation(len(pool))[:need]]
        for k, (a, b) in enumerate(p for p in pairs for _ in range(bcfg.shared_per_pair)):
            plan[a].append(order[k])
            plan[b].append(order[k])
        rest = order[n_shared:]
        for i, n in enumerate(lv):
            plan[n].extend(rest[i * unique_each:(i + 1) * unique_each])
    return plan


def _indoor(world, rng: np.random.Generator):
    """Indoor texts for a world laid out by :func:`lamp_core.sim.build_world` (walls, floors, halls)."""
    world.facades = [WALLS[int(rng.integers(len(WALLS)))] for _ in world.facades]
    grounds = []
    for g in world.zone_grounds:
        grounds.append(ROOM_FRONT if "sidewalk" in g else HALLS[int(rng.integers(len(HALLS)))])
    world.zone_grounds = grounds
    world.default_ground = CORRIDOR_FLOOR
    return world


def transitions(cfg: SimConfig, bcfg: BuildingConfig) -> tuple[list[dict], list[dict]]:
    """The lift (door at the corridor corner where the route starts) and the stair core (at the
    opposite corner), as site-file entries."""
    p = cfg.road_lines
    lift = {"id": "LIFT-1", "levels": list(bcfg.levels),
            "doors": {n: {"x": float(p[0]), "y": float(p[0]), "yaw": 0.0} for n in bcfg.levels},
            "time_s": bcfg.lift_time_s, "travel_s_per_m": bcfg.lift_travel_s_per_m}
    stairs = [{"id": f"STAIRS-{a}-{b}", "type": "stairs",
               "ends": [{"level": a, "x": float(p[-1]), "y": float(p[-1]), "yaw": np.pi / 2},
                        {"level": b, "x": float(p[-1]), "y": float(p[-1]), "yaw": np.pi / 2}],
               "length_m": float(bcfg.stair_length_m),
               "robot_usable": True}
              for a, b in zip(bcfg.levels[:-1], bcfg.levels[1:])]
    return [lift], stairs


def simulate_building(seed: int = 0, encoder=None, *, bcfg: BuildingConfig | None = None,
                      cfg_overrides: dict[str, Any] | None = None):
    """Simulate every level: ``(captures {level: Capture}, truths {level: dict}, site document)``."""
    bcfg = bcfg or BuildingConfig()
    base = sim_config("building", seed, **(cfg_overrides or {}))
    if encoder is None:
        encoder = get_encoder(MINILM_ID)
    plan = object_plan(base, bcfg, seed)
    captures, truths = {}, {}
    clock = 0.0
    for i, lv in enumerate(bcfg.levels):
        elev = i * bcfg.floor_height_m
        cfg = replace(base, level=lv, seed=seed * 10 + i)  # a layout of its own per level
        streams = _rng_streams(cfg.seed)
        world = _indoor(build_world(cfg, streams["layout"], streams["objects"], plan[lv]),
                        np.random.default_rng([cfg.seed, 15]))
        for o in world.objects:
            o.id = f"{lv}-{o.id}"
        cap, truth = simulate(cfg, encoder, world=world)
        cap.poses[:, 2] += elev
        cap.elevation = elev
        cap.stamp = cap.stamp + clock
        clock = float(cap.stamp.max()) + bcfg.lift_time_s + bcfg.lift_travel_s_per_m * bcfg.floor_height_m
        cap.meta = {**cap.meta, "building": {"levels": list(bcfg.levels), "elevation": elev}}
        for o in truth["objects"]:
            o["center"][2] += elev
            o["level"] = lv
        truth["starts"] = [[x, y, z + elev, yaw] for x, y, z, yaw in truth["starts"]]
        truth["elevation"] = elev
        truth["floorplan_boxes"] = len(world.boxes)
        captures[lv], truths[lv] = cap, (truth, world)
    lifts, stairs = transitions(base, bcfg)
    site = {"format": "lamp-site/1", "site": base.site, "robot_speed_mps": base.speed_mps,
            "levels": {lv: {"elevation": i * bcfg.floor_height_m, "capture": lv} for i, lv in enumerate(bcfg.levels)},
            "lifts": lifts, "stairs": stairs}
    return captures, truths, site


def read_site_truth(path: str | Path) -> tuple[dict, dict[str, dict]]:
    """``(site truth, {level: level truth})`` from a ``lamp-sim-site-truth/1`` file."""
    p = Path(path)
    doc = json.loads(p.read_text())
    if doc.get("format") != SITE_TRUTH_FORMAT:
        raise LampError(f"{p}: format is {doc.get('format')!r}, expected {SITE_TRUTH_FORMAT!r}", code="BAD_TRUTH",
                        pointer="/format")
    levels = {lv: json.loads((p.parent / d["truth"]).read_text()) for lv, d in doc["levels"].items()}
    return doc, levels

"""The simulated world: roads, buildings (occluders), ground regions and the objects placed
beside the roads (:func:`build_world`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import LampError
from .catalogue import (FACADES, LARGE_CATEGORIES, OPEN_GROUNDS, ROAD_GROUND, SIDEWALK_GROUND, SMALL_CATEGORIES,
                        Category)
from .config import ALLEY_M, OBJECT_CLEARANCE_M, SimConfig
from .vocabulary import HELDOUT_CATEGORIES, heldout_swaps, rephrase


@dataclass
class SimObject:
    """A placed object. ``center`` ``[3]`` and axis-aligned ``size`` ``[3]`` in world metres."""

    id: str
    name: str
    size_class: str
    center: np.ndarray
    size: np.ndarray
    description: str
    queries: tuple[str, ...]

    @property
    def footprint(self) -> np.ndarray:
        """``[4]`` xmin, ymin, xmax, ymax."""
        h = self.size[:2] / 2
        return np.array([self.center[0] - h[0], self.center[1] - h[1],
                         self.center[0] + h[0], self.center[1] + h[1]])


@dataclass
class World:
    """A site: buildings (occluders), ground regions and objects. Can be built by hand for tests."""

    bounds_min: np.ndarray
    """``[2]`` site minimum x, y."""
    bounds_max: np.ndarray
    """``[2]`` site maximum x, y."""
    boxes: np.ndarray
    """``[B, 4]`` building footprints xmin, ymin, xmax, ymax."""
    heights: np.ndarray
    """``[B]`` building heights (m)."""
    facades: list[str]
    """``[B]`` what each building's facade looks like."""
    objects: list[SimObject]
    zones: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    """``[Z, 4]`` ground regions (blocks) xmin, ymin, xmax, ymax; first match wins."""
    zone_grounds: list[str] = field(default_factory=list)
    """``[Z]`` the ground of each region."""
    default_ground: str = ROAD_GROUND
    """Ground outside every region (the roads)."""
    roads: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    """``[R, 4]`` road centreline segments x0, y0, x1, y1 (the full length of each road)."""
    road_width_m: float = 0.0

    def __post_init__(self) -> None:
        self.boxes = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 4)
        self.heights = np.asarray(self.heights, dtype=np.float64).reshape(-1)
        self.zones = np.asarray(self.zones, dtype=np.float64).reshape(-1, 4)
        self.roads = np.asarray(self.roads, dtype=np.float64).reshape(-1, 4)
        self.bounds_min = np.asarray(self.bounds_min, dtype=np.float64)
        self.bounds_max = np.asarray(self.bounds_max, dtype=np.float64)
        if len(self.heights) != len(self.boxes) or len(self.facades) != len(self.boxes):
            raise LampError(f"world has {len(self.boxes)} boxes, {len(self.heights)} heights, "
                            f"{len(self.facades)} facades", code="BAD_WORLD")
        if len(self.zone_grounds) != len(self.zones):
            raise LampError(f"world has {len(self.zones)} zones but {len(self.zone_grounds)} zone grounds",
                            code="BAD_WORLD")
        if len(self.boxes) and np.any(self.boxes[:, 2:] <= self.boxes[:, :2]):
            raise LampError("a building box has max <= min", code="BAD_WORLD")

    def background_texts(self) -> list[str]:
        """Every background string the camera can report (grounds, then facades), deduplicated."""
        return list(dict.fromkeys([self.default_ground, *self.zone_grounds, *self.facades]))


def _rng_streams(seed: int) -> dict[str, np.random.Generator]:
    names = ("layout", "objects", "trajectory", "noise")
    ss = np.random.SeedSequence(seed).spawn(len(names))
    return {n: np.random.default_rng(s) for n, s in zip(names, ss)}


def _boxes_overlap(a: np.ndarray, boxes: np.ndarray, gap: float) -> np.ndarray:
    """``[B]`` whether box ``a`` ``[4]`` grown by ``gap`` overlaps (open interiors) each of ``boxes``."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=bool)
    return ((a[0] - gap < boxes[:, 2]) & (a[2] + gap > boxes[:, 0])
            & (a[1] - gap < boxes[:, 3]) & (a[3] + gap > boxes[:, 1]))


def build_world(cfg: SimConfig, rng: np.random.Generator | None = None,
                obj_rng: np.random.Generator | None = None,
                categories: list[Category] | None = None) -> World:
    """Lay out roads, buildings and ground regions, then place the objects (``categories``:
    exactly these kinds instead of ``n_large`` + ``n_small`` drawn from :data:`CATALOGUE`)."""
    streams = _rng_streams(cfg.seed)
    rng = streams["layout"] if rng is None else rng
    obj_rng = streams["objects"] if obj_rng is None else obj_rng
    p = cfg.road_lines  # [k+1]
    rh = cfg.road_width_m / 2
    k = cfg.blocks_per_side
    blocks = [(i, j) for j in range(k) for i in range(k)]
    order = rng.permutation(len(blocks))
    open_set = set(order[: cfg.open_blocks].tolist())
    built = [b for b in order[cfg.open_blocks:].tolist()]
    n_split = cfg.n_buildings - len(built)
    split_set = set(built[:n_split])

    boxes, heights, facades, zones, grounds = [], [], [], [], []
    for b, (i, j) in enumerate(blocks):
        bx = np.array([p[i] + rh, p[j] + rh, p[i + 1] - rh, p[j + 1] - rh])  # block inside the roads
        if b in open_set:
            zones.append(bx)
            grounds.append(OPEN_GROUNDS[int(rng.integers(len(OPEN_GROUNDS)))])
            continue
        zones.append(bx)
        grounds.append(SIDEWALK_GROUND)
        s = rng.uniform(*cfg.setback_m, size=4)  # west, south, east, north
        fp = np.array([bx[0] + s[0], bx[1] + s[1], bx[2] - s[2], bx[3] - s[3]])
        parts = [fp]
        if b in split_set:
            axis = int(rng.integers(2))
            lo, hi = fp[axis], fp[axis + 2]
            cut = lo + (hi - lo) * rng.uniform(0.4, 0.6)
            a, c = fp.copy(), fp.copy()
            a[axis + 2] = cut - ALLEY_M / 2
            c[axis] = cut + ALLEY_M / 2
            parts = [a, c]
        for part in parts:
            boxes.append(part)
            heights.append(float(rng.uniform(*cfg.building_height_m)))
            facades.append(FACADES[int(rng.integers(len(FACADES)))])

    lo_end, hi_end = p[0], p[-1]
    roads = [[lo_end, y, hi_end, y] for y in p] + [[x, lo_end, x, hi_end] for x in p]
    world = World(bounds_min=np.zeros(2), bounds_max=np.full(2, cfg.size_m), boxes=np.array(boxes),
                  heights=np.array(heights), facades=facades, objects=[], zones=np.array(zones),
                  zone_grounds=grounds, default_ground=ROAD_GROUND, roads=np.array(roads),
                  road_width_m=cfg.road_width_m)
    world.objects = _place_objects(cfg, world, obj_rng, categories)
    return world


def _road_strips(cfg: SimConfig) -> np.ndarray:
    """``[2(k+1), 4]`` road surfaces as boxes."""
    p, rh, s = cfg.road_lines, cfg.road_width_m / 2, cfg.size_m
    return np.array([[0, y - rh, s, y + rh] for y in p] + [[x - rh, 0, x + rh, s] for x in p])


def _swap_in_new(cfg: SimConfig, large: list[Category], small: list[Category]
                 ) -> tuple[list[Category], list[Category]]:
    """A held-out site: :func:`~lamp_core.sim.vocabulary.heldout_swaps` of each size class's drawn
    categories replaced by categories never in the tuning catalogue (a generator of its own,
    ``(seed, 3)``, so the draw of the catalogue's categories does not move)."""
    rng = np.random.default_rng([cfg.seed, 3])
    out = []
    for drawn, cls in ((large, "large"), (small, "small")):
        new = [c for c in HELDOUT_CATEGORIES if c.size_class == cls]
        k = min(heldout_swaps(len(drawn)), len(new))
        drawn = list(drawn)
        if k:
            slots = rng.choice(len(drawn), k, replace=False)
            picks = rng.choice(len(new), k, replace=False)
            for s, j in zip(slots, picks):
                drawn[int(s)] = new[int(j)]
        out.append(drawn)
    return out[0], out[1]


def _place_objects(cfg: SimConfig, world: World, rng: np.random.Generator,
                   categories: list[Category] | None = None) -> list[SimObject]:
    if categories is None:
        large = [LARGE_CATEGORIES[i] for i in rng.choice(len(LARGE_CATEGORIES), cfg.n_large, replace=False)]
        small = [SMALL_CATEGORIES[i] for i in rng.choice(len(SMALL_CATEGORIES), cfg.n_small, replace=False)]
        if cfg.vocabulary == "heldout":
            large, small = _swap_in_new(cfg, large, small)
    else:
        large = [c for c in categories if c.size_class == "large"]
        small = [c for c in categories if c.size_class != "large"]
    large = [rephrase(c, cfg.vocabulary) for c in large]
    small = [rephrase(c, cfg.vocabulary) for c in small]
    p, rh = cfg.road_lines, cfg.road_width_m / 2
    strips = _road_strips(cfg)
    placed: list[np.ndarray] = []
    out: list[tuple[Category, np.ndarray, np.ndarray]] = []
    for cat in large + small:  # large first: they are the hardest to fit
        long_, short, h = cat.size
        for _ in range(2000):
            horizontal = bool(rng.integers(2))  # road along x (True) or along y
            line = int(rng.integers(len(p)))
            seg = int(rng.integers(len(p) - 1))
            a = p[seg] + rh + OBJECT_CLEARANCE_M + long_ / 2
            b = p[seg + 1] - rh - OBJECT_CLEARANCE_M - long_ / 2
            if b <= a:
                continue
            along = rng.uniform(a, b)
            base = rh + OBJECT_CLEARANCE_M + short / 2
            offset = base + rng.uniform(0.0, max(0.0, min(1.5, cfg.max_object_offset_m - base)))
            side = 1.0 if rng.integers(2) else -1.0
            across = p[line] + side * offset
            if horizontal:
                c, size = np.array([along, across, h / 2]), np.array([long_, short, h])
            else:
                c, size = np.array([across, along, h / 2]), np.array([short, long_, h])
            fp = np.array([c[0] - size[0] / 2, c[1] - size[1] / 2, c[0] + size[0] / 2, c[1] + size[1] / 2])
            if np.any(fp[:2] < world.bounds_min) or np.any(fp[2:] > world.bounds_max):
                continue
            if _boxes_overlap(fp, world.boxes, OBJECT_CLEARANCE_M).any():
                continue
            if _boxes_overlap(fp, strips, OBJECT_CLEARANCE_M - 1e-9).any():
                continue
            if placed and _boxes_overlap(fp, np.array(placed), OBJECT_CLEARANCE_M).any():
                continue
            placed.append(fp)
            out.append((cat, c, size))
            break
        else:
            raise LampError(f"could not place object {cat.name!r} ({cat.size} m) beside a road in "
                            f"{cfg.preset!r} (size_m={cfg.size_m}, seed={cfg.seed}): too little free "
                            f"space; raise setback_m or max_object_offset_m, or lower n_large/n_small",
                            code="SIM_PLACEMENT")
    perm = rng.permutation(len(out))  # ids do not reveal the size class
    objs = []
    for n, idx in enumerate(perm):
        cat, c, size = out[idx]
        objs.append(SimObject(id=f"obj-{n:02d}", name=cat.name, size_class=cat.size_class, center=c,
                              size=size, description=cat.description, queries=cat.queries))
    return objs

"""What defines a simulated site, its traversal and its sensor: :class:`SimConfig` and the
named presets (:func:`sim_config`)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from ..config import is_int, require, require_nonneg, require_positive
from ..errors import ConfigError
from ..presets import fields as preset_fields
from .catalogue import LARGE_CATEGORIES, MAX_HALF_DEPTH_M, SMALL_CATEGORIES
from .vocabulary import VOCABULARIES

OBJECT_CLEARANCE_M = 0.5
"""Minimum gap between an object's footprint and the road surface, a building or another object."""
ALLEY_M = 3.0
"""Width of the alley between the two buildings of a split block."""


@dataclass(frozen=True)
class SimConfig:
    """Everything that defines a simulated site, its traversal and its sensor."""

    preset: str = "custom"
    """Name of the preset this config came from (recorded in capture.json and truth.json)."""
    site: str = "sim-custom"
    """Site id written to the capture."""
    level: str = "L1"
    """Level name written to the capture."""
    size_m: float = 60.0
    """Side of the square site (m); the site is ``[0, size_m]²``."""
    blocks_per_side: int = 2
    """Blocks between roads per side; there are ``blocks_per_side + 1`` roads each way."""
    road_width_m: float = 6.0
    """Width of every road (m); the robot drives the centreline."""
    verge_m: float = 5.0
    """Free strip between the outer roads' edges and the site boundary (m)."""
    open_blocks: int = 1
    """Blocks left without a building (lawn, parking lot, plaza)."""
    n_buildings: int = 3
    """Buildings in all: one per built block, ``n_buildings - built blocks`` of them split in two."""
    setback_m: tuple[float, float] = (3.0, 4.5)
    """Range (m) of a building's distance from the road edge, drawn per side."""
    building_height_m: tuple[float, float] = (6.0, 20.0)
    """Range of building heights (m)."""
    n_large: int = 4
    """Large objects (≥ 1 m³), distinct categories."""
    n_small: int = 4
    """Small objects (< 1 m³), distinct categories."""
    max_object_offset_m: float = 6.0
    """Largest distance (m) of an object's centre from the nearest road centreline."""
    n_cameras: int = 4
    """Cameras per robot pose, at yaw offsets ``2π·j/n_cameras`` (front first)."""
    camera_height_m: float = 1.2
    """Height of the cameras above the ground (m)."""
    camera_pitch_deg: float = 5.0
    """Downward tilt of the optical axes (deg)."""
    step_m: float = 1.0
    """Distance driven between recorded robot poses (m)."""
    wander_m: float = 0.3
    """Amplitude of the smooth lateral wander around the road centreline (m)."""
    heading_jitter_deg: float = 2.0
    """Standard deviation of the per-step heading noise of the robot (deg)."""
    speed_mps: float = 1.0
    """Driving speed (m/s): sets the ``stamp`` column."""
    hfov_deg: float = 90.0
    """Horizontal field of view (deg)."""
    vfov_deg: float = 70.0
    """Vertical field of view (deg)."""
    max_range_m: float = 30.0
    """Objects and facades farther than this (m) are not seen."""
    salience_solid_angle_sr: float = 0.05
    """Solid angle (sr) at which an object gets weight 1/2 (weight ``a/(1+a)``, ``a = A/(d²·this)``)."""
    background_weight: float = 0.5
    """Weight of the background (ground + facade) term in the mixture."""
    noise: float = 0.2
    """Norm of the isotropic noise added to the normalised mixture before renormalising."""
    success_radius_m: float = 8.0
    """Success radius R (m) recorded in truth.json (see the module docstring for the choice)."""
    n_starts: int = 8
    """Start poses written to truth.json (on the roads)."""
    seed: int = 0
    """Seed of every random choice (layout, objects, trajectory, noise)."""
    vocabulary: str = "tuning"
    """Query phrasings of the truth (:mod:`lamp_core.sim.vocabulary`): ``tuning`` (the catalogue's)
    or ``heldout`` (other words for the same categories, and a few new categories placed too)."""

    def __post_init__(self) -> None:
        cls = "SimConfig"
        require(self.vocabulary in VOCABULARIES, cls, "vocabulary", self.vocabulary,
                f"must be one of {', '.join(VOCABULARIES)}")
        for f in ("preset", "site", "level"):
            v = getattr(self, f)
            require(isinstance(v, str) and bool(v.strip()), cls, f, v, "must be a non-empty string")
        require_positive(self, "size_m", "road_width_m", "camera_height_m", "step_m", "speed_mps",
                         "hfov_deg", "vfov_deg", "max_range_m", "salience_solid_angle_sr",
                         "success_radius_m", "max_object_offset_m")
        require_nonneg(self, "verge_m", "wander_m", "heading_jitter_deg", "background_weight", "noise")
        for f in ("blocks_per_side", "open_blocks", "n_buildings", "n_large", "n_small", "n_cameras",
                  "n_starts", "seed"):
            v = getattr(self, f)
            require(is_int(v), cls, f, v, "must be an integer")
        require(self.blocks_per_side >= 1, cls, "blocks_per_side", self.blocks_per_side, "must be >= 1")
        require(self.n_cameras >= 1, cls, "n_cameras", self.n_cameras, "must be >= 1")
        require(self.n_starts >= 1, cls, "n_starts", self.n_starts, "must be >= 1")
        require(self.seed >= 0, cls, "seed", self.seed, "must be >= 0")
        n_blocks = self.blocks_per_side ** 2
        require(0 <= self.open_blocks <= n_blocks, cls, "open_blocks", self.open_blocks,
                f"must be in [0, {n_blocks}] (blocks_per_side² blocks)")
        built = n_blocks - self.open_blocks
        require(built <= self.n_buildings <= 2 * built, cls, "n_buildings", self.n_buildings,
                f"must be in [{built}, {2 * built}]: one building per built block "
                f"({n_blocks} blocks - {self.open_blocks} open), at most two")
        require(0 <= self.n_large <= len(LARGE_CATEGORIES), cls, "n_large", self.n_large,
                f"must be in [0, {len(LARGE_CATEGORIES)}] (large catalogue categories)")
        require(0 <= self.n_small <= len(SMALL_CATEGORIES), cls, "n_small", self.n_small,
                f"must be in [0, {len(SMALL_CATEGORIES)}] (small catalogue categories)")
        require(self.n_large + self.n_small >= 1, cls, "n_large", self.n_large, "need at least one object")
        for f in ("setback_m", "building_height_m"):
            v = getattr(self, f)
            require(isinstance(v, tuple) and len(v) == 2 and all(math.isfinite(x) for x in v)
                    and 0 < v[0] <= v[1], cls, f, v, "must be a tuple (lo, hi) with 0 < lo <= hi")
        require(self.building_height_m[0] > self.camera_height_m, cls, "building_height_m",
                self.building_height_m, f"buildings must be taller than the cameras ({self.camera_height_m} m)")
        require(self.block_inner_m - 2 * self.setback_m[1] >= 2 * 2.0 + ALLEY_M, cls, "size_m", self.size_m,
                f"blocks are {self.block_inner_m:.1f} m inside the roads; with setbacks up to "
                f"{self.setback_m[1]} m a building (or the two halves of a split block) does not fit: "
                f"enlarge size_m or reduce blocks_per_side / road_width_m / setback_m")
        half = self.road_width_m / 2
        require(self.wander_m < half - 0.5, cls, "wander_m", self.wander_m,
                f"must stay below road half-width - 0.5 = {half - 0.5} m so the robot stays on the road")
        need = half + OBJECT_CLEARANCE_M + MAX_HALF_DEPTH_M
        require(self.max_object_offset_m >= need, cls, "max_object_offset_m", self.max_object_offset_m,
                f"must be >= road half-width + clearance + the deepest object's half-depth = {need} m")
        require(self.success_radius_m >= self.max_object_offset_m, cls, "success_radius_m",
                self.success_radius_m, f"must be >= max_object_offset_m ({self.max_object_offset_m} m), "
                f"or an object beside the road could not be reached from the road")
        require(self.hfov_deg < 180, cls, "hfov_deg", self.hfov_deg, "must be < 180")
        require(self.vfov_deg < 180, cls, "vfov_deg", self.vfov_deg, "must be < 180")
        require(abs(self.camera_pitch_deg) <= 45, cls, "camera_pitch_deg", self.camera_pitch_deg,
                "must be in [-45, 45]")

    @property
    def road_lines(self) -> np.ndarray:
        """Road centreline coordinates ``[blocks_per_side + 1]`` (the same for x and y)."""
        first = self.verge_m + self.road_width_m / 2
        return np.linspace(first, self.size_m - first, self.blocks_per_side + 1)

    @property
    def pitch_m(self) -> float:
        """Distance between neighbouring road centrelines (m)."""
        return (self.size_m - 2 * (self.verge_m + self.road_width_m / 2)) / self.blocks_per_side

    @property
    def block_inner_m(self) -> float:
        """Side of a block between the road edges (m)."""
        return self.pitch_m - self.road_width_m

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["setback_m"] = list(self.setback_m)
        d["building_height_m"] = list(self.building_height_m)
        return d


SIM_PRESETS: dict[str, SimConfig] = {name: SimConfig(preset=name, site=f"sim-{name}", **f)
                                     for name, f in preset_fields("sim").items()}
"""The simulator presets (``lamp_core.presets``: sizes and what each is for)."""


def sim_config(preset: str = "tiny", seed: int = 0, **overrides: Any) -> SimConfig:
    """The named preset with ``seed`` and any field ``overrides`` applied (validated)."""
    if preset not in SIM_PRESETS:
        raise ConfigError(f"unknown simulator preset {preset!r}; choose from {sorted(SIM_PRESETS)}",
                          pointer="preset")
    unknown = sorted(set(overrides) - set(SimConfig.__dataclass_fields__))
    if unknown:
        raise ConfigError(f"unknown SimConfig field(s) {unknown}; known: {sorted(SimConfig.__dataclass_fields__)}",
                          pointer=unknown[0])
    for k in ("setback_m", "building_height_m"):
        if k in overrides and isinstance(overrides[k], list):
            overrides[k] = tuple(overrides[k])
    return replace(SIM_PRESETS[preset], seed=seed, **overrides)

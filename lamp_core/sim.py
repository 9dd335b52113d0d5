"""The simulator: a procedural site, a robot driving it, and a **simulated** semantic camera.

**The sensor is simulated.** No CLIP weights can be downloaded on the machines this
project runs on, and a user trying the service should not need a robot, so this module
makes a site up and writes what a robot driving it *would* have recorded, in the
``lamp-capture/1`` format. The "images" are never rendered: each camera's embedding is a
mixture of the text embeddings (offline MiniLM, ``sentence-transformers:all-MiniLM-L6-v2``,
384-d) of what the camera sees, plus a background term and noise. It mimics what CLIP does
with a real photo, but it is not a photo and a map built from it is a map of a simulated
world. ``capture.json`` says so (``"simulated": true``, ``"sensor": "simulated semantic camera
(MiniLM text embeddings), not real images"``) and so does ``truth.json``. Real sites use
open_clip on real images.

World (z up, metres, REP 103):

- a square site ``[0, size_m]²``; a grid of ``blocks_per_side + 1`` roads each way (width
  ``road_width_m``, centrelines ``verge_m + road_width_m/2`` in from the boundary), so every
  free place is connected; the blocks between roads hold **occluding buildings**
  (axis-aligned boxes, set back from the road, some blocks split in two by an alley) or stay
  open (lawn, parking lot, plaza: they change the background the camera sees);
- **objects** from :data:`CATALOGUE` (65 categories), of two size classes as in the paper:
  *large* (bounding-box volume ≥ 1 m³) and *small* (< 1 m³). Each stands on the ground at
  the roadside: its footprint is off the road surface, clear of buildings and of the other
  objects, and its centre within ``max_object_offset_m`` of a road centreline. Each category
  has a *sensor description* (what the semantic camera "sees") and ≥ 2 *query phrasings* that
  differ from it (what a user would ask). Categories are not repeated within a site.

Robot: drives the road centrelines (with a small smooth lateral wander and heading jitter):
a lawnmower over the east-west roads, then over the north-south roads, then back to the
start along the perimeter. The two sweeps cross at every intersection and re-drive the
connecting segments, so the traversal has loops and revisits. Every ``step_m`` it records
``n_cameras`` cameras at evenly spaced yaw offsets (front first), ``camera_height_m`` up,
tilted down by ``camera_pitch_deg``; all cameras of one robot pose share a
``trajectory_step``. Poses are ``T_world_camera``, OpenCV camera axes
(:func:`lamp_core.geometry.camera_quat_from_yaw`).

Semantic camera (:class:`SemanticCamera`, vectorised over cameras in chunks). For camera
``c`` and object ``o``:

- *visible* when within ``max_range_m``, inside the horizontal FOV (widened by the object's
  angular half-width, weighted by the fraction of that width inside the image), its vertical
  extent overlaps the vertical FOV, and the 2-D segment camera → object centre crosses no
  building (a slab test; buildings are far taller than the camera, so occlusion is 2-D;
  objects do not occlude each other);
- *weight* ``w_co = a / (1 + a)``, ``a = A_o / (d² · Ω_ref)``, with ``A_o = max(sx, sy) · sz``
  the object's frontal area, ``d`` the 3-D distance to its centre and ``Ω_ref =
  salience_solid_angle_sr`` the solid angle at which an object gets weight 1/2 — an
  apparent-size (solid-angle) weight with a soft cap at 1, so it keeps growing as the camera
  closes in (a hard cap would make every view within some distance of a large object
  equally good); times the fraction of the object's angular width inside the image;
- *background*: the central ray is cast against the buildings; the first facade hit within
  range covers a fraction ``f`` of the image rows (its angular height over the vertical FOV),
  the ground covers ``1 - f``. The ground text is that of the region halfway to the facade
  (or to ``max_range_m/2``): road, sidewalk, lawn, parking lot, plaza;
- ``e_c = normalize(u_c + σ ξ)``, ``u_c = normalize(Σ_o w_co e(desc_o) + w_bg ((1 - f) e(ground)
  + f e(facade)))``, ``ξ ~ N(0, I/d)`` (so ``‖σ ξ‖ ≈ σ``), ``σ = noise``.

Success radius. The robot only ever drives the road centrelines, so the closest any node
of a map comes to an object is the object's lateral offset from the nearest centreline,
up to ``max_object_offset_m`` = 6 m in every preset (road half-width 3 m + 0.5 m clearance
+ the object's half-depth + up to 1.5 m more). Success needs ``R`` above that (a goal on the
road beside the object must count) and well below the spacing of objects along the roads
(tens of metres), so ``success_radius_m = 8`` m in all three presets: the road cross-section
sets the scale here, not the site's extent (the paper used 20 m on a 1.6 km × 1.8 km city
map). Validation requires ``success_radius_m ≥ max_object_offset_m``.

Ground truth (``truth.json``, format ``lamp-sim-truth/1``) lists bounds, obstacles, objects
(centre, size, size class, sensor description, queries), the road centrelines and ≥ 5 start
poses ``[x, y, z, yaw]`` on the roads (``z`` = camera height, as in the capture), and
``absent_queries``: up to 20 catalogue categories *not* placed on the site, with their query
phrasings (what a map answers for something it does not hold). Shortest
obstacle-free path lengths for SPL come from :func:`free_space_distance` (an exact
visibility graph over the building corners; a grid Dijkstra for cross-checking).

Everything is deterministic given ``seed`` (separate random streams for the layout, the
objects, the trajectory and the sensor noise).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from .capture import Capture, write_capture
from .config import require, require_nonneg, require_positive
from .errors import ConfigError, LampError
from .floorplan import write_nav2_map
from .fsio import replace_dir, staging_dir
from .geometry import camera_quat_from_yaw, make_poses, wrap_angle

TRUTH_FORMAT = "lamp-sim-truth/1"
SENSOR_NOTE = "simulated semantic camera (MiniLM text embeddings), not real images"
OBJECT_CLEARANCE_M = 0.5
"""Minimum gap between an object's footprint and the road surface, a building or another object."""
ALLEY_M = 3.0
"""Width of the alley between the two buildings of a split block."""
CHUNK = 4096
"""Cameras per vectorised batch of the semantic camera."""


# --------------------------------------------------------------------------------------
# Catalogue


@dataclass(frozen=True)
class Category:
    """One kind of object the simulator can place."""

    name: str
    """Identifier, e.g. ``fire_extinguisher``."""
    size_class: str
    """``large`` (bounding box ≥ 1 m³) or ``small`` (< 1 m³)."""
    size: tuple[float, float, float]
    """Bounding box (long side, short side, height) in metres."""
    description: str
    """What the semantic camera "sees" (embedded as the object's appearance)."""
    queries: tuple[str, ...]
    """How a user might ask for it; each differs from ``description``."""

    @property
    def volume(self) -> float:
        return float(self.size[0] * self.size[1] * self.size[2])


def _c(name: str, cls: str, size: tuple[float, float, float], desc: str, *queries: str) -> Category:
    return Category(name, cls, size, desc, tuple(queries))


CATALOGUE: tuple[Category, ...] = (
    # ---- large (>= 1 m^3)
    _c("bus_shelter", "large", (4.0, 1.6, 2.6), "a glass bus shelter with a bench and a printed timetable",
       "where can I wait for the bus", "bus stop"),
    _c("fountain", "large", (4.0, 4.0, 2.2), "a stone fountain spraying water into a round basin",
       "the water feature", "fountain in the square"),
    _c("delivery_truck", "large", (7.0, 2.5, 3.3), "a white box truck parked at the curb",
       "the parked lorry", "delivery vehicle"),
    _c("statue", "large", (1.6, 1.6, 3.5), "a bronze statue of a man standing on a stone pedestal",
       "the monument", "sculpture of a person"),
    _c("newspaper_kiosk", "large", (3.0, 2.4, 2.8), "a small kiosk selling newspapers, magazines and sweets",
       "where can I buy a magazine", "news stand"),
    _c("oak_tree", "large", (4.0, 4.0, 8.0), "a large oak tree with a wide green canopy",
       "the big shady tree", "a tree with lots of leaves"),
    _c("food_truck", "large", (6.0, 2.4, 3.0), "a colourful food truck with an open serving hatch",
       "somewhere to buy lunch", "street food van"),
    _c("phone_booth", "large", (1.1, 1.1, 2.4), "a red telephone booth with glass panels",
       "public payphone", "call box"),
    _c("shipping_container", "large", (6.1, 2.4, 2.6), "a rusty blue steel shipping container",
       "cargo box", "freight container"),
    _c("sedan_car", "large", (4.6, 1.8, 1.5), "a silver sedan car parked by the road",
       "a parked automobile", "somebody's car"),
    _c("city_bus", "large", (12.0, 2.5, 3.2), "a long city bus parked with its doors closed",
       "public transport coach", "the bus"),
    _c("gazebo", "large", (4.0, 4.0, 3.5), "a white wooden gazebo with a pointed roof",
       "pavilion in the park", "covered garden structure"),
    _c("flagpole", "large", (0.8, 0.8, 10.0), "a tall flagpole flying a large flag",
       "where is the flag", "flag mast"),
    _c("dumpster", "large", (2.0, 1.5, 1.4), "a green metal dumpster full of garbage bags",
       "large waste container", "skip for rubbish"),
    _c("vending_machine", "large", (1.0, 0.9, 1.9), "a vending machine stocked with soda cans and snacks",
       "where can I get a cold drink", "snack machine"),
    _c("ice_cream_cart", "large", (1.6, 0.9, 2.0), "an ice cream cart under a striped umbrella",
       "where can I buy gelato", "ice cream seller"),
    _c("info_board", "large", (2.0, 0.5, 2.3), "a large map of the campus on an information board",
       "site directory", "where can I see a map of the area"),
    _c("ev_charger", "large", (1.2, 0.7, 2.0), "an electric car charging station with a coiled cable",
       "place to charge an electric vehicle", "EV charger"),
    _c("atm", "large", (1.0, 0.9, 2.1), "an ATM kiosk with a screen and a keypad",
       "where can I withdraw money", "cash point"),
    _c("playground_slide", "large", (4.0, 1.5, 2.5), "a bright plastic slide on a children's playground",
       "kids play area", "playground"),
    _c("forklift", "large", (3.0, 1.2, 2.1), "a yellow forklift parked with its forks lowered",
       "lift truck for pallets", "warehouse vehicle"),
    _c("excavator", "large", (7.0, 3.0, 3.0), "a yellow excavator parked with its bucket on the ground",
       "digger", "construction machine"),
    _c("picnic_table", "large", (2.0, 1.8, 0.8), "a wooden picnic table with attached benches",
       "somewhere to eat outside", "outdoor dining table"),
    _c("portable_toilet", "large", (1.2, 1.2, 2.3), "a blue portable toilet cabin",
       "restroom", "porta-potty"),
    _c("pallet_stack", "large", (1.2, 1.0, 1.5), "a tall stack of wooden pallets",
       "pile of pallets", "wooden shipping platforms"),
    _c("tractor", "large", (3.6, 2.0, 2.8), "a green farm tractor with big rear wheels",
       "agricultural vehicle", "farm machine"),
    _c("bike_shed", "large", (5.0, 2.0, 2.2), "a roofed shelter with rows of parked bicycles",
       "covered bike parking", "where can I leave my bike"),
    _c("stage", "large", (6.0, 4.0, 3.0), "an outdoor concert stage with loudspeakers and lights",
       "where is the concert", "performance platform"),
    _c("ambulance", "large", (6.0, 2.3, 2.8), "a white ambulance with red stripes parked",
       "emergency medical vehicle", "paramedic van"),
    _c("fire_truck", "large", (9.0, 2.5, 3.2), "a red fire engine with a folded ladder on its roof",
       "fire brigade vehicle", "fire appliance"),
    _c("recycling_station", "large", (4.0, 1.2, 1.6),
       "a row of colourful recycling containers for glass and paper",
       "where do I recycle bottles", "recycling point"),
    _c("motorboat_trailer", "large", (6.0, 2.2, 2.5), "a small motorboat sitting on a road trailer",
       "a boat", "vessel parked on land"),
    # ---- small (< 1 m^3)
    _c("fire_extinguisher", "small", (0.25, 0.25, 0.6), "a red fire extinguisher on a metal stand",
       "where can I find something to put out a fire", "fire extinguisher"),
    _c("trash_bin", "small", (0.6, 0.6, 1.0), "a grey metal litter bin",
       "where can I throw away my rubbish", "garbage can"),
    _c("bicycle", "small", (1.7, 0.5, 1.0), "a bicycle leaning on its kickstand",
       "a bike", "a push bike to ride"),
    _c("traffic_cone", "small", (0.4, 0.4, 0.7), "an orange traffic cone with reflective stripes",
       "road marker pylon", "safety cone"),
    _c("mailbox", "small", (0.5, 0.5, 1.3), "a blue postal mailbox on the sidewalk",
       "where can I post a letter", "post box"),
    _c("fire_hydrant", "small", (0.4, 0.4, 0.8), "a red fire hydrant at the curb",
       "water outlet for firefighters", "fire plug"),
    _c("parking_meter", "small", (0.3, 0.3, 1.4), "a coin-operated parking meter on a pole",
       "where do I pay for parking", "parking ticket machine"),
    _c("potted_plant", "small", (0.6, 0.6, 1.0), "a terracotta pot holding a leafy green plant",
       "a plant in a planter", "potted greenery"),
    _c("bench", "small", (1.8, 0.6, 0.8), "a wooden park bench with iron armrests",
       "somewhere to sit down", "a seat"),
    _c("street_lamp", "small", (0.3, 0.3, 5.0), "a black cast-iron street lamp",
       "lamp post", "streetlight"),
    _c("stop_sign", "small", (0.75, 0.1, 2.2), "a red octagonal stop sign on a pole",
       "traffic sign telling drivers to halt", "stop sign"),
    _c("shopping_cart", "small", (0.9, 0.6, 1.0), "an abandoned metal shopping cart",
       "supermarket trolley", "grocery cart"),
    _c("suitcase", "small", (0.5, 0.3, 0.7), "a black rolling suitcase standing on the ground",
       "lost luggage", "travel bag"),
    _c("backpack", "small", (0.35, 0.25, 0.5), "a blue backpack lying on the pavement",
       "someone's rucksack", "school bag"),
    _c("skateboard", "small", (0.8, 0.25, 0.12), "a skateboard with green wheels",
       "board for skating", "skate deck"),
    _c("wheelchair", "small", (1.1, 0.65, 0.95), "an empty wheelchair",
       "mobility chair", "chair with wheels for disabled people"),
    _c("e_scooter", "small", (1.1, 0.45, 1.1), "an electric kick scooter parked on its stand",
       "e-scooter", "rental scooter"),
    _c("drinking_fountain", "small", (0.5, 0.5, 1.0), "a stainless steel drinking fountain",
       "where can I get a drink of water", "water bubbler"),
    _c("bollard", "small", (0.3, 0.3, 1.0), "a yellow steel bollard",
       "short post that blocks cars", "traffic post"),
    _c("first_aid_box", "small", (0.4, 0.3, 1.2), "a green first aid box mounted on a post",
       "medical supplies", "where can I find bandages"),
    _c("defibrillator", "small", (0.5, 0.3, 1.5), "a public defibrillator cabinet marked with a heart symbol",
       "AED", "device to restart a heart"),
    _c("sandwich_board", "small", (0.6, 0.5, 1.0), "a chalkboard sandwich sign advertising coffee",
       "cafe advertisement", "A-frame sign"),
    _c("toolbox", "small", (0.5, 0.25, 0.3), "a red metal toolbox",
       "tool kit", "box of wrenches and screwdrivers"),
    _c("guitar_case", "small", (1.1, 0.4, 0.15), "a black guitar case lying on the ground",
       "musical instrument case", "someone's guitar"),
    _c("soccer_ball", "small", (0.22, 0.22, 0.22), "a black and white soccer ball on the ground",
       "football", "a ball to kick"),
    _c("doghouse", "small", (1.0, 0.8, 0.9), "a small wooden doghouse",
       "shelter for a pet dog", "kennel"),
    _c("gas_cylinder", "small", (0.35, 0.35, 1.2), "a tall blue gas cylinder",
       "propane tank", "compressed gas bottle"),
    _c("traffic_light", "small", (0.4, 0.4, 3.5), "a traffic light showing red on a pole",
       "signal at the intersection", "stoplight"),
    _c("birdbath", "small", (0.6, 0.6, 0.9), "a stone birdbath on a pedestal",
       "water bowl for birds", "bird bath"),
    _c("lawn_mower", "small", (1.0, 0.5, 1.0), "a red push lawn mower",
       "grass cutter", "machine for cutting the lawn"),
    _c("wheelbarrow", "small", (1.4, 0.6, 0.7), "a metal wheelbarrow full of soil",
       "garden cart", "barrow for carrying dirt"),
    _c("stepladder", "small", (0.8, 0.6, 1.8), "an aluminium stepladder standing open",
       "something to climb up on", "step ladder"),
    _c("fruit_crate", "small", (0.6, 0.4, 0.3), "a wooden crate of red apples",
       "box of fruit", "apples"),
)
LARGE_CATEGORIES = tuple(c for c in CATALOGUE if c.size_class == "large")
SMALL_CATEGORIES = tuple(c for c in CATALOGUE if c.size_class == "small")
MAX_HALF_DEPTH_M = max(c.size[1] for c in CATALOGUE) / 2
"""Largest half short side in the catalogue (objects stand with their long side along the road)."""

ROAD_GROUND = "an asphalt road with white lane markings"
SIDEWALK_GROUND = "a concrete sidewalk along a street"
OPEN_GROUNDS = ("a grassy lawn", "an empty parking lot with painted lines",
                "a paved plaza with square stone tiles", "a gravel yard")
FACADES = ("a red brick building facade with rows of windows", "a glass office building facade",
           "a grey concrete wall of a building", "a white stucco house wall with shuttered windows",
           "a building entrance with glass doors", "a corrugated metal warehouse wall")


# --------------------------------------------------------------------------------------
# Configuration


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

    def __post_init__(self) -> None:
        cls = "SimConfig"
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
            require(isinstance(v, int) and not isinstance(v, bool), cls, f, v, "must be an integer")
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


SIM_PRESETS: dict[str, SimConfig] = {
    # 60 m x 60 m, 3 buildings, 8 objects, ~1.4k poses: about a second.
    "tiny": SimConfig(preset="tiny", site="sim-tiny", size_m=60.0, blocks_per_side=2, open_blocks=1,
                      n_buildings=3, setback_m=(3.0, 4.5), building_height_m=(6.0, 20.0),
                      n_large=4, n_small=4, step_m=1.0, max_range_m=30.0),
    # 130 m x 130 m, 16 buildings, 20 objects, ~11k poses: a few seconds.
    "small": SimConfig(preset="small", site="sim-small", size_m=130.0, blocks_per_side=4, open_blocks=3,
                       n_buildings=16, setback_m=(3.0, 5.0), building_height_m=(6.0, 25.0),
                       n_large=10, n_small=10, step_m=0.5, max_range_m=40.0),
    # 340 m x 340 m, 64 buildings, 40 objects (20 large, 20 small), > 50k poses.
    "campus": SimConfig(preset="campus", site="sim-campus", size_m=340.0, blocks_per_side=8, open_blocks=10,
                        n_buildings=64, setback_m=(3.0, 8.0), building_height_m=(8.0, 30.0),
                        n_large=20, n_small=20, step_m=0.5, max_range_m=50.0),
    # 1000 m x 1000 m (1 km²), 10 x 10 blocks (~98 m), 100 buildings, 60 objects (30 large, 30
    # small), a 23.6 km route. Traversal density: one robot pose per metre driven (4 cameras),
    # ~94k poses, ~47k graph nodes before sampling: sized so that simulate + build fit in about
    # 15 min on 2 cores (half the campus's 0.5 m step, which would double the poses).
    "city": SimConfig(preset="city", site="sim-city", size_m=1000.0, blocks_per_side=10, open_blocks=20,
                      n_buildings=100, setback_m=(3.0, 10.0), building_height_m=(8.0, 40.0),
                      n_large=30, n_small=30, step_m=1.0, max_range_m=50.0),
    # One level of the 3-level indoor ``building`` (lamp_core.sim_building): 57 m x 57 m, corridors
    # 3 m wide, walled rooms and open halls, 12 objects of an indoor catalogue per level.
    "building": SimConfig(preset="building", site="sim-building", size_m=57.0, blocks_per_side=3,
                          road_width_m=3.0, verge_m=1.5, open_blocks=2, n_buildings=8, setback_m=(2.5, 3.5),
                          building_height_m=(3.0, 3.0), n_large=6, n_small=6, max_object_offset_m=4.5,
                          success_radius_m=5.0, step_m=1.0, wander_m=0.2, max_range_m=20.0, n_starts=6),
}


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


# --------------------------------------------------------------------------------------
# World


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


def _place_objects(cfg: SimConfig, world: World, rng: np.random.Generator,
                   categories: list[Category] | None = None) -> list[SimObject]:
    if categories is None:
        large = [LARGE_CATEGORIES[i] for i in rng.choice(len(LARGE_CATEGORIES), cfg.n_large, replace=False)]
        small = [SMALL_CATEGORIES[i] for i in rng.choice(len(SMALL_CATEGORIES), cfg.n_small, replace=False)]
    else:
        large = [c for c in categories if c.size_class == "large"]
        small = [c for c in categories if c.size_class != "large"]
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


# --------------------------------------------------------------------------------------
# Trajectory


@dataclass
class Trajectory:
    """Robot base poses, one per ``trajectory_step``."""

    positions: np.ndarray
    """``[S, 3]`` base positions at camera height (m)."""
    headings: np.ndarray
    """``[S]`` robot heading (rad), jitter included."""
    centreline: np.ndarray
    """``[S, 2]`` the same poses on the exact road centreline (no wander)."""
    road_headings: np.ndarray
    """``[S]`` direction of travel along the road (rad), no jitter."""
    length_m: float


def route_waypoints(cfg: SimConfig) -> np.ndarray:
    """``[W, 2]`` corners of the driven route along the road centrelines (start = end region)."""
    p = list(cfg.road_lines)
    k = len(p) - 1
    wps = [(p[0], p[0])]
    forward = True
    x_to = p[0]
    for j in range(k + 1):  # lawnmower over the east-west roads
        x_to = p[k] if forward else p[0]
        wps.append((x_to, p[j]))
        if j < k:
            wps.append((x_to, p[j + 1]))
        forward = not forward
    cols = p[::-1] if x_to == p[k] else p
    y = p[k]
    for i, x in enumerate(cols):  # lawnmower over the north-south roads
        y = p[0] if y == p[k] else p[k]
        wps.append((x, y))
        if i < k:
            wps.append((cols[i + 1], y))
    x = cols[-1]
    if (x, y) != (p[0], p[0]):  # back to the start along the perimeter roads
        if x != p[0] and y != p[0]:
            wps.append((p[k], p[0]))
        wps.append((p[0], p[0]))
    arr = np.array(wps, dtype=np.float64)
    keep = np.r_[True, np.any(np.abs(np.diff(arr, axis=0)) > 1e-9, axis=1)]
    return arr[keep]


def build_trajectory(cfg: SimConfig, rng: np.random.Generator | None = None) -> Trajectory:
    """Resample the route every ``step_m`` and add lateral wander and heading jitter."""
    rng = _rng_streams(cfg.seed)["trajectory"] if rng is None else rng
    wps = route_waypoints(cfg)  # [W, 2]
    seg = np.diff(wps, axis=0)  # [W-1, 2]
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.r_[0.0, np.cumsum(seg_len)]
    total = float(cum[-1])
    s = np.arange(0.0, total + 1e-9, cfg.step_m)  # [S]
    si = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    u = (s - cum[si]) / seg_len[si]
    centre = wps[si] + u[:, None] * seg[si]  # [S, 2]
    road_heading = np.arctan2(seg[si, 1], seg[si, 0])
    normal = np.stack([-np.sin(road_heading), np.cos(road_heading)], axis=1)  # [S, 2] left of travel
    ph = rng.uniform(0, 2 * np.pi, size=2)
    w = cfg.wander_m * (0.6 * np.sin(2 * np.pi * s / 17.0 + ph[0]) + 0.4 * np.sin(2 * np.pi * s / 7.3 + ph[1]))
    xy = centre + w[:, None] * normal
    heading = wrap_angle(road_heading + np.deg2rad(cfg.heading_jitter_deg) * rng.standard_normal(len(s)))
    pos = np.concatenate([xy, np.full((len(s), 1), cfg.camera_height_m)], axis=1)
    return Trajectory(positions=pos, headings=np.asarray(heading), centreline=centre,
                      road_headings=road_heading, length_m=total)


def camera_rig(cfg: SimConfig, traj: Trajectory) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cameras of every step: ``poses [N, 7]`` (T_world_camera, xyzw), ``steps [N]``, ``yaws [N]``.

    Rows are step-major: row ``s·n_cameras + j`` is camera ``j`` of step ``s``.
    """
    S, n = len(traj.positions), cfg.n_cameras
    offsets = 2 * np.pi * np.arange(n) / n  # [n]
    yaws = wrap_angle(traj.headings[:, None] + offsets[None, :]).reshape(-1)  # [N]
    pos = np.repeat(traj.positions, n, axis=0)  # [N, 3]
    quats = camera_quat_from_yaw(yaws, np.deg2rad(cfg.camera_pitch_deg))  # [N, 4]
    steps = np.repeat(np.arange(S, dtype=np.int64), n)
    return make_poses(pos, quats), steps, np.asarray(yaws)


def plan_counts(cfg: SimConfig) -> dict[str, Any]:
    """Sizes of the site ``cfg`` describes, from the world and trajectory only (no embeddings)."""
    world = build_world(cfg)
    traj = build_trajectory(cfg)
    return {"size_m": cfg.size_m, "buildings": len(world.boxes), "objects": len(world.objects),
            "large": sum(o.size_class == "large" for o in world.objects),
            "small": sum(o.size_class == "small" for o in world.objects),
            "steps": len(traj.positions), "poses": len(traj.positions) * cfg.n_cameras,
            "route_m": traj.length_m}


# --------------------------------------------------------------------------------------
# Geometry helpers (slab tests)


def _slab(P: np.ndarray, D: np.ndarray, boxes: np.ndarray,
          tmax: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Parametric overlap of rays ``P + t·D`` (``P, D`` ``[M, 2]``, ``t ∈ [0, tmax]``) with the
    open interiors of ``boxes`` ``[B, 4]``: returns ``(t_enter, t_exit)`` ``[M, B]``."""
    lo = boxes[None, :, :2]  # [1, B, 2]
    hi = boxes[None, :, 2:]
    Pm = P[:, None, :]  # [M, 1, 2]
    zero = (np.abs(D) < 1e-15)[:, None, :]  # [M, 1, 2]
    inv = 1.0 / np.where(np.abs(D) < 1e-15, 1.0, D)[:, None, :]
    t1 = (lo - Pm) * inv  # [M, B, 2]
    t2 = (hi - Pm) * inv
    inside = (Pm > lo) & (Pm < hi)
    tmin_ax = np.where(zero, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    tmax_ax = np.where(zero, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    t_enter = np.maximum(tmin_ax.max(axis=2), 0.0)
    tm = np.asarray(tmax, dtype=np.float64)
    t_exit = np.minimum(tmax_ax.min(axis=2), tm[:, None] if tm.ndim else tm)
    return t_enter, t_exit


def segments_hit_boxes(P: np.ndarray, Q: np.ndarray, boxes: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """``[M]`` whether segment ``P[m] → Q[m]`` (``[M, 2]``) passes through the interior of any box
    ``[B, 4]`` (overlap longer than ``tol`` metres; grazing an edge or a corner is not a hit)."""
    P = np.asarray(P, dtype=np.float64).reshape(-1, 2)
    Q = np.asarray(Q, dtype=np.float64).reshape(-1, 2)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    out = np.zeros(len(P), dtype=bool)
    if len(boxes) == 0 or len(P) == 0:
        return out
    step = max(1, 2_000_000 // max(1, len(boxes)))
    for a in range(0, len(P), step):
        p, d = P[a:a + step], Q[a:a + step] - P[a:a + step]
        te, tx = _slab(p, d, boxes, 1.0)
        overlap = tx - te  # [m, B]; -inf when a degenerate segment misses
        overlap = np.where(overlap > 0, overlap, 0.0) * np.linalg.norm(d, axis=1)[:, None]
        out[a:a + step] = (overlap > tol).any(axis=1)
    return out


def points_in_boxes(xy: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """``[M]`` whether each point ``[M, 2]`` lies strictly inside any box ``[B, 4]``."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    if len(boxes) == 0:
        return np.zeros(len(xy), dtype=bool)
    x, y = xy[:, 0:1], xy[:, 1:2]
    return ((x > boxes[None, :, 0]) & (x < boxes[None, :, 2])
            & (y > boxes[None, :, 1]) & (y < boxes[None, :, 3])).any(axis=1)


# --------------------------------------------------------------------------------------
# Semantic camera


class SemanticCamera:
    """The simulated sensor: camera poses -> unit embeddings of what they would see.

    ``encoder`` is any text encoder (``embed_text(list[str]) -> [M, d]``); each description
    and background is embedded once.
    """

    def __init__(self, world: World, cfg: SimConfig, encoder):
        self.world, self.cfg, self.encoder = world, cfg, encoder
        self.bg_texts = world.background_texts()
        bg_index = {t: i for i, t in enumerate(self.bg_texts)}
        self.zone_bg = np.array([bg_index[g] for g in world.zone_grounds], dtype=np.int64)  # [Z]
        self.facade_bg = np.array([bg_index[f] for f in world.facades], dtype=np.int64)  # [B]
        self.default_bg = bg_index[world.default_ground]
        descs = [o.description for o in world.objects]
        emb = np.asarray(encoder.embed_text(descs + self.bg_texts), dtype=np.float64)  # [O + T, d]
        self.dim = int(encoder.dim)
        if emb.shape != (len(descs) + len(self.bg_texts), self.dim):
            raise LampError(f"encoder {getattr(encoder, 'id', encoder)!r} returned shape {emb.shape} for "
                            f"{len(descs) + len(self.bg_texts)} texts, expected dim {self.dim}",
                            code="WRONG_DIMENSION")
        self.obj_emb = emb[: len(descs)]  # [O, d]
        self.bg_emb = emb[len(descs):]  # [T, d]
        objs = world.objects
        self.centers = np.array([o.center for o in objs], dtype=np.float64).reshape(-1, 3)  # [O, 3]
        self.sizes = np.array([o.size for o in objs], dtype=np.float64).reshape(-1, 3)  # [O, 3]
        self.area = self.sizes[:, :2].max(axis=1) * self.sizes[:, 2] if len(objs) else np.zeros(0)  # [O]
        self.radius = 0.5 * np.hypot(self.sizes[:, 0], self.sizes[:, 1])  # [O]

    # -- geometry ---------------------------------------------------------------------
    def object_weights(self, positions: np.ndarray, yaws: np.ndarray) -> np.ndarray:
        """``[N, O]`` mixture weight of each object for cameras at ``positions [N, 3]`` with
        optical-axis headings ``yaws [N]`` (0 = not visible)."""
        cfg = self.cfg
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
        N, O = len(positions), len(self.centers)
        W = np.zeros((N, O))
        if O == 0 or N == 0:
            return W
        half_h = np.deg2rad(cfg.hfov_deg) / 2
        half_v = np.deg2rad(cfg.vfov_deg) / 2
        pitch = np.deg2rad(cfg.camera_pitch_deg)
        v_lo, v_hi = -pitch - half_v, -pitch + half_v  # elevation interval seen
        for a in range(0, N, CHUNK):
            pos, yaw = positions[a:a + CHUNK], yaws[a:a + CHUNK]
            dxy = self.centers[None, :, :2] - pos[:, None, :2]  # [C, O, 2]
            dh = np.linalg.norm(dxy, axis=2)  # [C, O]
            dz = self.centers[None, :, 2] - pos[:, None, 2]  # [C, O]
            d3 = np.sqrt(dh ** 2 + dz ** 2)
            r = self.radius[None, :]
            in_range = dh - r <= cfg.max_range_m
            bearing = np.abs(wrap_angle(np.arctan2(dxy[..., 1], dxy[..., 0]) - yaw[:, None]))  # [C, O]
            hw = np.where(dh > r, np.arcsin(np.clip(r / np.maximum(dh, 1e-9), 0, 1)), np.pi)  # angular half-width
            frac_h = np.clip((half_h + hw - bearing) / (2 * hw), 0.0, 1.0)  # part of the width in view
            near = np.maximum(dh - r, 0.1)
            top = self.centers[None, :, 2] + self.sizes[None, :, 2] / 2 - pos[:, None, 2]
            bot = self.centers[None, :, 2] - self.sizes[None, :, 2] / 2 - pos[:, None, 2]
            in_v = (np.arctan2(top, near) >= v_lo) & (np.arctan2(bot, near) <= v_hi)
            a_rel = self.area[None, :] / (np.maximum(d3, 0.1) ** 2 * cfg.salience_solid_angle_sr)  # [C, O]
            w = a_rel / (1.0 + a_rel)  # soft cap at 1: still grows as the camera closes in
            w = w * frac_h * (in_range & in_v)
            ci, oi = np.nonzero(w > 0)
            if len(ci) and len(self.world.boxes):
                occ = segments_hit_boxes(pos[ci, :2], self.centers[oi, :2], self.world.boxes)
                w[ci[occ], oi[occ]] = 0.0
            W[a:a + CHUNK] = w
        return W

    def background(self, positions: np.ndarray, yaws: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Background of each camera: ``ground [N]`` and ``facade [N]`` indices into
        ``bg_texts`` (facade -1 when no building is in range) and the facade's image fraction ``f [N]``."""
        cfg, world = self.cfg, self.world
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
        N = len(positions)
        ground = np.full(N, self.default_bg, dtype=np.int64)
        facade = np.full(N, -1, dtype=np.int64)
        frac = np.zeros(N)
        half_v = np.deg2rad(cfg.vfov_deg) / 2
        pitch = np.deg2rad(cfg.camera_pitch_deg)
        for a in range(0, N, CHUNK):
            pos, yaw = positions[a:a + CHUNK], yaws[a:a + CHUNK]
            d = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)  # [C, 2]
            dist = np.full(len(pos), np.inf)
            if len(world.boxes):
                te, tx = _slab(pos[:, :2], d, world.boxes, cfg.max_range_m)  # [C, B]
                te = np.where(tx - te > 1e-9, te, np.inf)
                b = np.argmin(te, axis=1)
                dist = te[np.arange(len(pos)), b]
                hit = np.isfinite(dist)
                facade[a:a + CHUNK] = np.where(hit, self.facade_bg[b], -1)
                h_rel = world.heights[b] - pos[:, 2]  # roof above the camera
                dd = np.maximum(dist, 0.1)
                up = np.minimum(np.arctan2(h_rel, dd), -pitch + half_v)
                down = np.maximum(-np.arctan2(pos[:, 2], dd), -pitch - half_v)
                f = np.clip((up - down) / (2 * half_v), 0.0, 1.0)
                frac[a:a + CHUNK] = np.where(hit, f, 0.0)
            look = 0.5 * np.minimum(dist, cfg.max_range_m)
            gp = pos[:, :2] + look[:, None] * d  # [C, 2] ground point between camera and facade
            if len(world.zones):
                z = world.zones
                inz = ((gp[:, None, 0] >= z[None, :, 0]) & (gp[:, None, 0] <= z[None, :, 2])
                       & (gp[:, None, 1] >= z[None, :, 1]) & (gp[:, None, 1] <= z[None, :, 3]))  # [C, Z]
                anyz = inz.any(axis=1)
                first = np.argmax(inz, axis=1)
                ground[a:a + CHUNK] = np.where(anyz, self.zone_bg[first], self.default_bg)
        return ground, facade, frac

    # -- embeddings -------------------------------------------------------------------
    def clean_mixture(self, positions: np.ndarray, yaws: np.ndarray) -> np.ndarray:
        """``[N, d]`` float64 unnormalised mixture ``Σ w e(desc) + w_bg ((1-f) e(ground) + f e(facade))``."""
        W = self.object_weights(positions, yaws)  # [N, O]
        ground, facade, f = self.background(positions, yaws)
        mix = W @ self.obj_emb if self.obj_emb.size else np.zeros((len(W), self.dim))  # [N, d]
        bg = (1.0 - f)[:, None] * self.bg_emb[ground]
        has = facade >= 0
        bg[has] += f[has, None] * self.bg_emb[facade[has]]
        return mix + self.cfg.background_weight * bg

    def render(self, positions: np.ndarray, yaws: np.ndarray,
               rng: np.random.Generator | None = None) -> np.ndarray:
        """``[N, d]`` float32 unit embeddings (noise from ``rng``; none when ``cfg.noise == 0``)."""
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
        out = np.zeros((len(positions), self.dim), dtype=np.float32)  # [N, d]
        rng = rng or np.random.default_rng(self.cfg.seed)
        for a in range(0, len(positions), CHUNK):
            u = self.clean_mixture(positions[a:a + CHUNK], yaws[a:a + CHUNK])  # [C, d]
            n = np.linalg.norm(u, axis=1, keepdims=True)
            if np.any(n < 1e-12):
                raise LampError("semantic camera produced an empty view (background_weight 0 and no "
                                "object in view); set background_weight > 0", code="SIM_EMPTY_VIEW")
            u = u / n
            if self.cfg.noise > 0:
                u = u + self.cfg.noise * rng.standard_normal(u.shape) / math.sqrt(self.dim)
            out[a:a + CHUNK] = (u / np.linalg.norm(u, axis=1, keepdims=True)).astype(np.float32)
        return out


# --------------------------------------------------------------------------------------
# Simulation and ground truth


ABSENT_CATEGORIES = 20
"""Most absent categories written to truth.json (``absent_queries``; two phrasings each)."""


def absent_queries(cfg: SimConfig, world: World, n: int = ABSENT_CATEGORIES) -> list[dict[str, Any]]:
    """Queries for catalogue categories that were **not** placed on this site, phrased like the
    real ones (their catalogue query phrasings): at most ``n`` categories, picked by a
    generator of their own (``seed``, 1) so that no other random stream moves. Each entry is
    ``{"id", "name", "size_class", "queries"}``; a benchmark asks them to see what a map
    answers for something it does not hold."""
    placed = {o.name for o in world.objects}
    pool = [c for c in CATALOGUE if c.name not in placed]
    rng = np.random.default_rng([cfg.seed, 1])
    pick = np.sort(rng.choice(len(pool), size=min(n, len(pool)), replace=False)) if pool else []
    return [{"id": f"absent-{i:02d}", "name": pool[j].name, "size_class": pool[j].size_class,
             "queries": list(pool[j].queries)} for i, j in enumerate(pick)]


def truth_dict(cfg: SimConfig, world: World, traj: Trajectory, starts: np.ndarray,
               encoder_id: str) -> dict[str, Any]:
    """The ``lamp-sim-truth/1`` document."""
    return {
        "format": TRUTH_FORMAT, "site": cfg.site, "level": cfg.level, "preset": cfg.preset, "seed": cfg.seed,
        "simulated": True, "sensor": SENSOR_NOTE, "encoder": encoder_id,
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


def simulate(cfg: SimConfig, encoder=None, *, seed: int | None = None,
             world: World | None = None) -> tuple[Capture, dict[str, Any]]:
    """Simulate ``cfg`` (with ``seed`` overriding ``cfg.seed`` when given); ``world``: drive
    this world instead of the one ``cfg`` lays out (the multi-level ``building`` preset).

    Returns the capture (embeddings from the simulated semantic camera, encoder ``encoder.id``;
    default the offline MiniLM) and the ground-truth dict (``lamp-sim-truth/1``).
    """
    if not isinstance(cfg, SimConfig):
        raise ConfigError(f"simulate needs a SimConfig, got {type(cfg).__name__}; use sim_config(preset)")
    if seed is not None:
        cfg = replace(cfg, seed=seed)
    if encoder is None:
        from .encoders import MINILM_ID, get_encoder

        encoder = get_encoder(MINILM_ID)
    streams = _rng_streams(cfg.seed)
    if world is None:
        world = build_world(cfg, streams["layout"], streams["objects"])
    traj = build_trajectory(cfg, streams["trajectory"])
    poses, steps, yaws = camera_rig(cfg, traj)
    camera = SemanticCamera(world, cfg, encoder)
    emb = camera.render(poses[:, :3], yaws, streams["noise"])  # [N, d]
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
    return cap, truth


FLOORPLAN_RESOLUTION_M = 0.5
"""Cell size (m) of the floor plan the simulator writes next to its capture."""


def world_floorplan(cfg: SimConfig, resolution: float = FLOORPLAN_RESOLUTION_M):
    """The site's floor plan as a Nav2 map would have it, from the simulator's own world (never
    from the evaluation truth): buildings occupied, roads and open blocks free, a one-cell
    unknown margin around the site. The layout is rebuilt from ``cfg.seed``'s streams, so
    it is the world :func:`simulate` drove through."""
    from .floorplan import plan_from_boxes

    streams = _rng_streams(cfg.seed)
    world = build_world(cfg, streams["layout"], streams["objects"])
    plan = plan_from_boxes(world.bounds_min, world.bounds_max, world.boxes, resolution, margin_m=resolution)
    return replace(plan, source={"format": "simulator", "preset": cfg.preset, "seed": cfg.seed})


def write_sim(out_dir, preset: str = "tiny", seed: int = 0, cfg_overrides: dict[str, Any] | None = None,
              encoder=None) -> Path:
    """Simulate a preset and write the capture directory with ``truth.json`` inside (atomically).

    ``building`` (several levels) writes one capture per level plus the site file instead
    (:func:`lamp_core.sim_building.write_building`)."""
    if preset == "building":
        from .sim_building import write_building

        return write_building(out_dir, seed=seed, encoder=encoder, cfg_overrides=cfg_overrides)
    cfg = sim_config(preset, seed, **(cfg_overrides or {}))
    cap, truth = simulate(cfg, encoder)
    out = Path(out_dir)
    with staging_dir(out) as tmp_parent:
        tmp = write_capture(cap, tmp_parent / "capture")
        (tmp / "truth.json").write_text(json.dumps(truth, indent=1))
        write_nav2_map(world_floorplan(cfg), tmp)  # map.yaml + map.pgm, as a real site's Nav2 map
        replace_dir(tmp, out)
    return out


# --------------------------------------------------------------------------------------
# Free-space distances (SPL's l*)


def _truth_boxes(truth: dict) -> np.ndarray:
    obs = truth.get("obstacles")
    if not isinstance(obs, list):
        raise LampError("truth has no 'obstacles' list", code="BAD_TRUTH", pointer="/obstacles")
    try:
        boxes = np.array([[*o["min"][:2], *o["max"][:2]] for o in obs], dtype=np.float64).reshape(-1, 4)
    except (KeyError, TypeError, ValueError) as e:
        raise LampError(f"truth obstacles must be {{'min': [x, y], 'max': [x, y]}}: {e}", code="BAD_TRUTH",
                        pointer="/obstacles") from None
    if not np.isfinite(boxes).all() or np.any(boxes[:, 2:] <= boxes[:, :2]):
        raise LampError("truth obstacle with non-finite or empty extent", code="BAD_TRUTH", pointer="/obstacles")
    return boxes


def _xy(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if len(a) < 2 or not np.isfinite(a[:2]).all():
        raise LampError(f"{name} must be finite [x, y, ...], got {v!r}", code="BAD_POSE", pointer=name)
    return a[:2]


def segment_hits_obstacle(truth: dict, p, q) -> bool:
    """Whether the straight segment ``p → q`` (x, y; extra coordinates ignored) passes through
    the interior of any obstacle of ``truth`` (touching an edge or corner does not count)."""
    return bool(segments_hit_boxes(_xy(p, "p")[None], _xy(q, "q")[None], _truth_boxes(truth))[0])


_CORNER_CACHE: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
_CORNER_EPS = 1e-6


def _corner_graph(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Box corners pushed ``_CORNER_EPS`` outwards (those free of every box) ``[K, 2]`` and their
    pairwise visibility distances ``[K, K]`` (``inf`` where the segment crosses a box)."""
    key = boxes.tobytes()
    hit = _CORNER_CACHE.get(key)
    if hit is not None:
        return hit
    e = _CORNER_EPS
    x0, y0, x1, y1 = boxes[:, 0] - e, boxes[:, 1] - e, boxes[:, 2] + e, boxes[:, 3] + e
    c = np.concatenate([np.stack([x0, y0], 1), np.stack([x1, y0], 1), np.stack([x1, y1], 1),
                        np.stack([x0, y1], 1)])  # [4B, 2]
    c = c[~points_in_boxes(c, boxes)]
    K = len(c)
    ii, jj = np.triu_indices(K, 1)
    D = np.full((K, K), np.inf)
    if K:
        blocked = segments_hit_boxes(c[ii], c[jj], boxes)
        d = np.linalg.norm(c[ii] - c[jj], axis=1)
        d[blocked] = np.inf
        D[ii, jj] = d
        D[jj, ii] = d
    if len(_CORNER_CACHE) > 16:
        _CORNER_CACHE.clear()
    _CORNER_CACHE[key] = (c, D)
    return c, D


def free_space_distance(truth: dict, start_xy, target_xy, radius: float, cell: float | None = None) -> float:
    """Length (m) of the shortest obstacle-free path from ``start_xy`` to the disc of ``radius``
    around ``target_xy`` (``inf`` when there is none; 0 when the start is in the disc).

    ``cell=None``: exact shortest path among the axis-aligned obstacles — Dijkstra on the
    visibility graph of start and box corners, then a last straight leg to the disc (towards
    its centre, or to one of 64 points on its rim when the centre is hidden, which
    overestimates by at most ``radius·(1 - cos(π/64))``). ``cell=<m>``: 8-connected grid
    Dijkstra on cells of that size inside ``truth["bounds"]`` (approximate; a cross-check).
    """
    require(isinstance(radius, (int, float)) and math.isfinite(radius) and radius >= 0, "free_space_distance",
            "radius", radius, "must be a finite number >= 0")
    boxes = _truth_boxes(truth)
    s, t = _xy(start_xy, "start_xy"), _xy(target_xy, "target_xy")
    if points_in_boxes(s[None], boxes)[0]:
        raise LampError(f"start {s.tolist()} is inside an obstacle", code="BAD_POSE", pointer="start_xy")
    if cell is not None:
        return _grid_distance(truth, boxes, s, t, float(radius), float(cell))
    if np.linalg.norm(s - t) <= radius:
        return 0.0
    corners, Dcc = _corner_graph(boxes)
    K = len(corners)
    nodes = np.concatenate([s[None], corners])  # [V, 2], node 0 = start
    V = K + 1
    G = np.full((V, V), np.inf)
    G[1:, 1:] = Dcc
    if K:
        d0 = np.linalg.norm(corners - s, axis=1)
        d0[segments_hit_boxes(np.repeat(s[None], K, 0), corners, boxes)] = np.inf
        G[0, 1:] = d0
        G[1:, 0] = d0
    fin = np.isfinite(G)
    rows, cols = np.nonzero(fin)
    graph = csr_matrix((np.maximum(G[rows, cols], 1e-12), (rows, cols)), shape=(V, V))
    dist = dijkstra(graph, directed=False, indices=0)  # [V]
    reach = np.isfinite(dist)
    ang = 2 * np.pi * np.arange(64) / 64
    rim = t[None] + radius * np.stack([np.cos(ang), np.sin(ang)], 1)  # [64, 2]
    rim = rim[~points_in_boxes(rim, boxes)] if radius > 0 else np.zeros((0, 2))
    targets = np.concatenate([t[None], rim])  # [T, 2]
    vi = np.nonzero(reach)[0]
    P = np.repeat(nodes[vi], len(targets), 0)
    Q = np.tile(targets, (len(vi), 1))
    vis = ~segments_hit_boxes(P, Q, boxes).reshape(len(vi), len(targets))
    leg = np.linalg.norm(nodes[vi, None, :] - targets[None], axis=2)  # [R, T]
    leg[:, 0] = np.maximum(leg[:, 0] - radius, 0.0)
    total = np.where(vis, dist[vi, None] + leg, np.inf)
    return float(total.min()) if total.size else math.inf


def _grid_distance(truth: dict, boxes: np.ndarray, s: np.ndarray, t: np.ndarray, radius: float,
                   cell: float) -> float:
    require(math.isfinite(cell) and cell > 0, "free_space_distance", "cell", cell, "must be a finite number > 0")
    b = truth.get("bounds") or {}
    try:
        lo, hi = np.asarray(b["min"][:2], float), np.asarray(b["max"][:2], float)
    except (KeyError, TypeError):
        raise LampError("truth has no 'bounds' {'min', 'max'} (needed by the grid distance)", code="BAD_TRUTH",
                        pointer="/bounds") from None
    lo = np.minimum(lo, np.minimum(s, t) - cell)
    hi = np.maximum(hi, np.maximum(s, t) + cell)
    W, H = int(np.ceil((hi[0] - lo[0]) / cell)), int(np.ceil((hi[1] - lo[1]) / cell))
    if W * H > 4_000_000:
        raise LampError(f"grid of {W}x{H} cells is too large; use a larger cell", code="BAD_QUERY")
    xs, ys = lo[0] + cell * (np.arange(W) + 0.5), lo[1] + cell * (np.arange(H) + 0.5)
    X, Y = np.meshgrid(xs, ys)  # [H, W]
    free = ~points_in_boxes(np.stack([X.ravel(), Y.ravel()], 1), boxes).reshape(H, W)
    idx = np.full((H, W), -1, dtype=np.int64)
    idx[free] = np.arange(int(free.sum()))
    rows, cols, wts = [], [], []
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        y0, y1 = 0, H - dy
        x0, x1 = max(0, -dx), W - max(0, dx)
        a = free[y0:y1, x0:x1] & free[y0 + dy:y1 + dy, x0 + dx:x1 + dx]
        if dx and dy:  # no corner cutting
            a &= free[y0 + dy:y1 + dy, x0:x1] & free[y0:y1, x0 + dx:x1 + dx]
        rows.append(idx[y0:y1, x0:x1][a])
        cols.append(idx[y0 + dy:y1 + dy, x0 + dx:x1 + dx][a])
        wts.append(np.full(int(a.sum()), cell * math.hypot(dx, dy)))
    n = int(free.sum())
    graph = csr_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    si = (int((s[1] - lo[1]) // cell), int((s[0] - lo[0]) // cell))
    if idx[si] < 0:
        raise LampError(f"start {s.tolist()} falls in a blocked grid cell", code="BAD_POSE", pointer="start_xy")
    dist = dijkstra(graph, directed=False, indices=int(idx[si]))
    near = free & (np.hypot(X - t[0], Y - t[1]) <= max(radius, 0.75 * cell))
    if not near.any():
        return math.inf
    return float(dist[idx[near]].min())

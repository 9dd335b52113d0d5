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

Per-object observations (optional, ``write_sim(..., observations=True)``, ``lamp sim
--object-observations``; the benchmark's sites always have them): ``observations.npz``
(:mod:`lamp_core.observations`) beside the capture, one row per visible (camera, object)
pair: the object's description embedding at its bearing and range from the camera (its
centre, floor plane, exact: an idealised per-object detector with depth) and its weight
``w_co`` in the image-level mixture, plus each camera's ground and facade. Computed from the
same terms as the image-level embeddings, which are unchanged by it. The map build ignores
it (the implicit map trains on image-level embeddings, as in the paper); the grid baseline
that localises splats it (:meth:`lamp_core.baselines.GridMap.build_observed`).

Vocabularies (:mod:`.vocabulary`, ``SimConfig.vocabulary``): ``tuning`` asks for each
object by its catalogue query phrasings; ``heldout`` by a second set written once, before
any run on it (other words for the same categories), and swaps a quarter (1–4) of each size
class's drawn categories for categories never in the tuning catalogue. The sensor
descriptions do not change: only how the truth's queries are phrased, and which objects a
held-out site holds.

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

The package, one concern a module (each imports only those above it in this list):

- :mod:`.catalogue`: the object kinds and background texts;
- :mod:`.vocabulary`: the held-out phrasings and the new categories;
- :mod:`.config`: :class:`SimConfig`, the presets and :func:`sim_config`;
- :mod:`.world`: :class:`World` and :func:`build_world` (roads, buildings, objects);
- :mod:`.trajectory`: the driven route and the camera rig;
- :mod:`.camera`: :class:`SemanticCamera`, the simulated sensor;
- :mod:`.truth`: the ``lamp-sim-truth/1`` document;
- :mod:`.level`: :func:`simulate` (one level) and the world's floor plan;
- :mod:`.building`: the 3-level indoor ``building`` preset;
- :mod:`.write`: :func:`write_sim` and :func:`write_building` (atomic directories);
- :mod:`.distance`: free-space distances over a truth (SPL's ``l*``).

The slab tests (:func:`segments_hit_boxes`, :func:`points_in_boxes`) are geometry and live in
:mod:`lamp_core.geometry`; they are re-exported here.
"""

from __future__ import annotations

from ..geometry import points_in_boxes, segments_hit_boxes
from .building import (INDOOR_CATALOGUE, INDOOR_LARGE, INDOOR_SMALL, SITE_TRUTH_FORMAT, BuildingConfig,
                       object_plan, read_site_truth, simulate_building, transitions)
from .camera import CHUNK, SemanticCamera
from .catalogue import (CATALOGUE, FACADES, LARGE_CATEGORIES, MAX_HALF_DEPTH_M, OPEN_GROUNDS, ROAD_GROUND,
                        SIDEWALK_GROUND, SMALL_CATEGORIES, Category)
from .config import ALLEY_M, OBJECT_CLEARANCE_M, SIM_PRESETS, SimConfig, sim_config
from .distance import free_space_distance, segment_hits_obstacle
from .level import FLOORPLAN_RESOLUTION_M, simulate, simulate_observed, world_floorplan
from .trajectory import Trajectory, build_trajectory, camera_rig, plan_counts, route_waypoints
from .truth import ABSENT_CATEGORIES, SENSOR_NOTE, TRUTH_FORMAT, absent_queries, truth_dict
from .vocabulary import HELDOUT_CATEGORIES, HELDOUT_QUERIES, VOCABULARIES, vocabulary_catalogue
from .world import SimObject, World, _rng_streams, build_world
from .write import write_building, write_sim

__all__ = [
    "ABSENT_CATEGORIES", "ALLEY_M", "CATALOGUE", "CHUNK", "FACADES", "FLOORPLAN_RESOLUTION_M", "HELDOUT_CATEGORIES",
    "HELDOUT_QUERIES", "INDOOR_CATALOGUE", "VOCABULARIES", "simulate_observed", "vocabulary_catalogue",
    "INDOOR_LARGE", "INDOOR_SMALL", "LARGE_CATEGORIES", "MAX_HALF_DEPTH_M", "OBJECT_CLEARANCE_M", "OPEN_GROUNDS",
    "ROAD_GROUND", "SENSOR_NOTE", "SIDEWALK_GROUND", "SIM_PRESETS", "SITE_TRUTH_FORMAT", "SMALL_CATEGORIES",
    "TRUTH_FORMAT", "BuildingConfig", "Category", "SemanticCamera", "SimConfig", "SimObject", "Trajectory", "World",
    "_rng_streams", "absent_queries", "build_trajectory", "build_world", "camera_rig", "free_space_distance",
    "object_plan", "plan_counts", "points_in_boxes", "read_site_truth", "route_waypoints", "segment_hits_obstacle",
    "segments_hit_boxes", "sim_config", "simulate", "simulate_building", "transitions", "truth_dict",
    "world_floorplan", "write_building", "write_sim",
]

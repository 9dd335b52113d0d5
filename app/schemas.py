"""Request and response models of the HTTP API (JSON, snake_case, ROS message shapes).

Poses follow ``geometry_msgs/Pose``: ``{"position": {"x","y","z"}, "orientation": {"x","y","z","w"}}``
in the site's ``map`` frame (REP 103/105: right-handed, z up, metres). Quaternions are
always objects, never bare arrays. Every pose in a response carries ``level_name`` and
``yaw`` (rad, counter-clockwise from +x).

Which body frame a pose's orientation describes is part of its name (``lamp_core.query``):

* ``pose`` everywhere in a query answer: a REP 103 **base_link** pose (x forward, z up) at the
  level's ground height (its elevation) — what Nav2 ``NavigateToPose`` /
  ``NavigateThroughPoses`` expect; ``nav_path`` is a ready ``nav_msgs/Path``;
* ``camera_pose``: the **camera** pose ``T_map_camera`` with OpenCV optical axes (z forward,
  x right, y down), as stored in the map. (Graph nodes of ``/v1/sites/.../nodes`` are camera
  poses under ``pose``, as before.)
"""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, TypeAdapter, model_validator
from pydantic_core import PydanticCustomError


def _as_utc(v: datetime) -> datetime:
    """SQLite drops the zone of stored times: they are UTC."""
    return v.replace(tzinfo=timezone.utc) if v.tzinfo is None else v.astimezone(timezone.utc)


UtcDateTime = Annotated[datetime, AfterValidator(_as_utc)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ---------------------------------------------------------------------- geometry
class Point(_Strict):
    """A position (m) in the map frame (``geometry_msgs/Point``)."""

    x: float
    y: float
    z: float = 0.0


MAX_COORDINATE_M = 1e7
"""Largest |coordinate| (m) a request may give (10 000 km): beyond it squares of distances lose
all precision; real starts are also refused far sooner (START_OFF_MAP)."""
Coordinate = Annotated[float, Field(ge=-MAX_COORDINATE_M, le=MAX_COORDINATE_M, allow_inf_nan=False)]


class StartPoint(Point):
    """A start position (m) in the map frame, each coordinate within +-1e7 m."""

    x: Coordinate
    y: Coordinate
    z: Coordinate = 0.0


class Quaternion(_Strict):
    """A unit Hamilton quaternion (``geometry_msgs/Quaternion``, scalar ``w`` last)."""

    x: float
    y: float
    z: float
    w: float


class Pose(_Strict):
    """``geometry_msgs/Pose``."""

    position: Point
    orientation: Quaternion


# ---------------------------------------------------------------------- query request
def _well_formed_text(v: str | None) -> str | None:
    """Goal text must be valid Unicode (a lone surrogate such as ``"\\udc00"`` is not text) and not blank."""
    if v is not None:
        try:
            v.encode("utf-8")
        except UnicodeEncodeError as e:
            raise PydanticCustomError("BAD_GOAL", "text has a lone surrogate at character {pos}: send valid "
                                                  "Unicode (UTF-8)", {"pos": e.start}) from None
        if not v.strip():
            raise PydanticCustomError("EMPTY_TEXT", "the goal text is empty or only whitespace")
    return v


_TEXT_DOC = "Natural-language goal, embedded with the map's encoder (non-blank, valid Unicode)."
_EMBEDDING_DOC = "A goal embedding of the map's dimension (normalised by the service)."
_IMAGE_DOC = "Base64 image (PNG/JPEG); only on maps whose encoder embeds images (open_clip)."


class TextGoal(_Strict):
    """A goal given as text (one of the three forms of ``Goal``)."""

    text: str = Field(description=_TEXT_DOC, json_schema_extra={"pattern": r"\S"})


class EmbeddingGoal(_Strict):
    """A goal given as an embedding (one of the three forms of ``Goal``)."""

    embedding: list[float] = Field(description=_EMBEDDING_DOC)


class ImageGoal(_Strict):
    """A goal given as an image (one of the three forms of ``Goal``)."""

    image: str = Field(description=_IMAGE_DOC)


class Goal(_Strict):
    """What to look for: exactly one of ``text``, ``embedding`` or ``image``.

    The service validates a goal with this one model, so every malformed goal gets the same
    ``BAD_GOAL`` / ``EMPTY_TEXT`` problem. Its JSON schema is the ``oneOf`` of ``TextGoal``,
    ``EmbeddingGoal`` and ``ImageGoal``: named objects with no shared property, which generators
    such as openapi-python-client turn into a typed union (a ``oneOf`` of partial objects beside
    nullable ``properties`` dropped ``POST /v1/query`` from generated clients)."""

    text: Annotated[str | None, AfterValidator(_well_formed_text)] = Field(None, description=_TEXT_DOC)
    embedding: list[float] | None = Field(None, description=_EMBEDDING_DOC)
    image: str | None = Field(None, description=_IMAGE_DOC)

    @classmethod
    def __get_pydantic_json_schema__(cls, core_schema, handler) -> dict[str, Any]:
        return {"title": "Goal", "description": "What to look for: exactly one of `text` (TextGoal), `embedding` "
                                                "(EmbeddingGoal) or `image` (ImageGoal).",
                "oneOf": handler(TypeAdapter(TextGoal | EmbeddingGoal | ImageGoal).core_schema)["anyOf"]}

    @model_validator(mode="after")
    def _exactly_one(self) -> "Goal":
        given = [k for k in ("text", "embedding", "image") if getattr(self, k) is not None]
        if len(given) != 1:
            raise PydanticCustomError("BAD_GOAL", "the goal needs exactly one of text, embedding or image; "
                                                  "got {got}", {"got": ", ".join(given) or "none"})
        return self


class StartPose(_Strict):
    """A start pose: ``position`` with either ``orientation`` (quaternion) or ``yaw`` (rad)."""

    position: StartPoint
    orientation: Quaternion | None = None
    yaw: float | None = Field(None, description="Heading (rad, CCW from +x), instead of `orientation`.")

    @model_validator(mode="after")
    def _one_rotation(self) -> "StartPose":
        if (self.orientation is None) == (self.yaw is None):
            raise ValueError("give exactly one of 'orientation' (quaternion) or 'yaw' (rad)")
        return self


class Time(BaseModel):
    """``builtin_interfaces/Time``."""

    sec: int
    nanosec: int = Field(ge=0, le=999_999_999)


class Header(_Strict):
    """``std_msgs/Header`` of a ``PoseStamped`` start (``frame_id`` must be ``map``)."""

    frame_id: str = Field(description="Must be 'map' (REP 105).")
    stamp: Time | None = None


class Start(_Strict):
    """Where the robot is, in the ``map`` frame: ``pose`` (``position`` + ``orientation`` or
    ``yaw``), ``position`` + ``yaw`` directly, or a ``geometry_msgs/PoseStamped``
    (``header`` + ``pose``)."""

    level_name: str | None = Field(None, description="Level (floor) of the start; optional on one-level sites.")
    header: Header | None = Field(None, description="PoseStamped header; `header.frame_id` must be 'map'.")
    frame_id: str = Field("map", description="Must be 'map' (REP 105): poses in 'odom' drift.")
    pose: StartPose | None = None
    position: StartPoint | None = None
    yaw: float | None = Field(None, description="Heading (rad, CCW from +x), with `position`.")
    orientation_frame: Literal["base_link", "camera"] = Field(
        "base_link", description="Whether `pose.orientation` is a REP 103 body (x forward, z up) or an "
                                 "OpenCV camera (z forward) orientation.")

    @model_validator(mode="after")
    def _one_form(self) -> "Start":
        if self.pose is not None and (self.position is not None or self.yaw is not None):
            raise ValueError("give either 'pose' or 'position' + 'yaw', not both")
        if self.header is not None and self.pose is None:
            raise ValueError("a PoseStamped start ('header') needs 'pose'")
        if self.pose is None:
            if self.position is None:
                raise ValueError("missing 'pose' (or 'position' + 'yaw')")
            if self.yaw is None:
                raise ValueError("'position' needs 'yaw' (rad); or send 'pose' with an orientation")
        return self


class QueryOptions(_Strict):
    """Planner options; omitted ones take the map's defaults (``PlannerConfig``)."""

    top_k: int = Field(5, ge=1, description="Number of candidate goals returned (distinct places).")
    fine: bool | None = Field(None, strict=True, description="Run the fine stage's field search (omitted: the "
                                                           "planner's default, off); the approach step runs either way.")
    lambda_dist: float | None = Field(None, ge=0, le=1000,
                                      description="Distance penalty (per m) of the fine stage (paper: 5).")
    n_candidates: int | None = Field(None, ge=1, le=4096, description="Candidate poses of the fine stage.")
    candidate_radius_m: float | None = Field(None, gt=0, le=100, description="Radius of fine candidates (m).")
    refine_steps: int | None = Field(None, ge=0, le=500, description="Adam steps of the fine stage.")
    max_offset_from_visited_m: float | None = Field(
        None, ge=0, le=100, description="How far (m) the refined and approached goal may be from a visited position.")
    approach_m: float | None = Field(
        None, ge=0, le=100, description="The goal's last step (m) along its camera's optical axis, towards what it "
                                        "sees (default 2; 0: the goal is the pose the target is seen from).")
    candidate_separation_m: float | None = Field(None, ge=0, le=1000,
                                                 description="Minimum distance (m) between top-k candidates.")
    seed: int | None = Field(None, ge=0, le=2**32 - 1,
                             description="Seed of fine-stage sampling (queries are deterministic).")
    found_threshold: float | None = Field(
        None, ge=0, le=1, description="Confidence below which the answer says `found: false` (planner default).")
    keyframes: bool | None = Field(None, strict=True, description="Score the map's keyframe memory beside the "
                                                               "field in the coarse stage (omitted: on).")
    keyframe_margin: float | None = Field(None, ge=-2, le=2, description="A keyframe is the goal when its cosine "
                                          "beats the field's best coarse score by more than this (default 0).")
    return_node_scores: bool = Field(False, strict=True,
                                     description="Include the cosine of every graph node (`node_scores`).")
    nav_path_spacing_m: float | None = Field(
        None, ge=0.05, le=1000, description="Longest gap (m) between `nav_path` via-points (default 2).")
    max_start_distance_m: float | None = Field(
        None, gt=0, le=100_000, description="A start farther (m) from everything the robot drove (graph nodes, "
                                            "edge polylines, the kept traversal) is refused with START_OFF_MAP "
                                            "(default `LAMP_MAX_START_DISTANCE_M`, 25).")
    detail: Literal["lean", "full"] = Field(
        "lean", description="`lean` (default): what a robot drives and a fleet decides on, paths simplified to "
                            "`path_tolerance_m`. `full`: adds `candidates`, the coarse path's node poses and the "
                            "unsimplified polylines (the viewer asks for it).")
    path_tolerance_m: float | None = Field(
        None, gt=0, le=100, description="Lean answers keep coarse waypoints and fine poses within this distance "
                                        "(m) of the full polylines (default 0.25).")
    allow_stairs: bool | None = Field(None, strict=True, description="On a site of several levels, let the route "
                                      "take stairs (default: the site's setting, off). Ignored on one level.")


class QueryRequest(_Strict):
    """``POST /v1/query``."""

    site_id: str = Field(..., min_length=1, max_length=128)
    goal: Goal
    start: Start
    options: QueryOptions = Field(default_factory=QueryOptions)
    client_id: str | None = Field(
        None, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9._:/-]*$",
        description="Optional robot or client id (e.g. `amr-07`): shown in the operators' live fleet view; "
                    "never used as a metric label.")

    def contract_dict(self) -> dict:
        """``{goal, start, options}`` as ``lamp_core.query.run_query`` takes it."""
        return self.model_dump(mode="json", exclude_none=True, include={"goal", "start", "options"})


# ---------------------------------------------------------------------- query response
# The answer is built by lamp_core.query.answer (one owner for CLI, HTTP and viewer); these
# models document and validate it (extra="forbid": a field the models do not declare fails).
class PoseOnLevel(_Strict):
    """A base_link pose on a level (coarse-path waypoints)."""

    level_name: str
    pose: Pose = Field(description="REP 103 base_link pose at the level's ground height (elevation).")
    yaw: float = Field(description="Heading (rad, CCW from +x).")


class PlacedPose(PoseOnLevel):
    """A place the robot can drive to, with the camera pose the map scored there."""

    camera_pose: Pose = Field(description="Camera pose T_map_camera (OpenCV optical axes: z forward, y down).")


class StartOut(PoseOnLevel):
    node_id: int = Field(description="Graph node the route first passes (the start itself may be mid-edge).")
    distance_to_graph_m: float | None = Field(
        description="Distance (m, floor plane) from the start to the driven graph (nodes, edge polylines, "
                    "the kept traversal).")


class GoalOut(PlacedPose):
    score: float = Field(description="Cosine similarity of the field's mean direction to the goal.")
    kappa: float = Field(description="vMF concentration of the field at the goal (certainty).")
    mean_cosine: float | None = Field(None, description="Expected cosine A_d(kappa) under the vMF.")
    node_id: int = Field(description="Graph node the coarse stage chose.")


class CandidateOut(PlacedPose):
    node_id: int
    score: float
    kappa: float


class PathNode(PlacedPose):
    node_id: int


class CoarsePath(_Strict):
    level_name: str
    node_ids: list[int] = Field(description="Graph nodes the route passes (shortest path, Dijkstra), in order.")
    nodes: list[PathNode] | None = Field(None, description="`detail: full` only: those nodes with their poses.")
    waypoints: list[PoseOnLevel] = Field(
        description="Driven polyline from the start, onto the graph at its point nearest the start, along the "
                    "route to the graph's point nearest the goal; base_link headings along the path. Simplified "
                    "to `options.path_tolerance_m` unless `detail: full`.")
    length_m: float = Field(description="Metres of the unsimplified polyline.")


class FinePath(_Strict):
    level_name: str
    poses: list[PlacedPose] = Field(description="From the end of the coarse path (the graph's point nearest the "
                                                "goal) to the goal: a few metres. Simplified unless `detail: full`.")
    length_m: float


class PoseStamped(_Strict):
    """``geometry_msgs/PoseStamped``."""

    header: Header
    pose: Pose


class NavPath(_Strict):
    """``nav_msgs/Path`` (rosbridge JSON): via-points for Nav2 ``FollowPath`` / ``NavigateThroughPoses``."""

    header: Header
    poses: list[PoseStamped] = Field(description="base_link poses at most `nav_path_spacing_m` apart; the last is "
                                                 "`goal.pose`.")


class Leg(_Strict):
    """The route on one level (one Nav2 ``NavigateThroughPoses`` per leg)."""

    level_name: str
    elevation_m: float
    coarse_path: CoarsePath
    fine_path: FinePath | None = Field(description="The fine path: on the goal's level only (null on a leg "
                                                   "that ends at a lift or stairs).")
    nav_path: NavPath
    length_m: float | None = Field(None, description="Metres driven on this leg (coarse + fine).")


class DoorPose(_Strict):
    """Where the robot stands at a lift door or stair end (``base_link`` in ``map``)."""

    x: float
    y: float
    yaw: float


class Transition(_Strict):
    """A ride between two legs: ``legs[i]`` ends at ``from_pose`` on ``from_level``, ``legs[i + 1]``
    starts at ``to_pose`` on ``to_level`` (Open-RMF: the fleet adapter runs the lift session)."""

    type: Literal["lift", "stairs", "ramp"]
    id: str
    from_level: str
    to_level: str
    cost_m: float = Field(description="Route cost of the ride in metres (a lift's seconds at the site's robot "
                                      "speed; a stair's length).")
    from_pose: DoorPose
    to_pose: DoorPose


class Timing(_Strict):
    text_embed: float
    coarse: float
    fine: float
    total: float


class QueryResponse(_Strict):
    query_id: str
    site_id: str
    level_name: str
    frame_id: Literal["map"] = "map"
    found: bool = Field(description="The goal is judged present on this map (`confidence` >= the threshold).")
    confidence: float | None = Field(None, description="0..1: how sure the service is that the goal is on this map.")
    detail: Literal["lean", "full"] = Field("lean", description="The answer's detail (`options.detail`).")
    start: StartOut
    goal: GoalOut
    candidates: list[CandidateOut] | None = Field(None, description="`detail: full` only: the best distinct "
                                                  "places, best first.")
    coarse_path: CoarsePath | None = Field(description="The route on the goal's level; null on a route over "
                                                       "several levels (see `legs`).")
    fine_path: FinePath | None = Field(description="Null on a route over several levels (see `legs`).")
    nav_path: NavPath | None = Field(description="Via-points to drive (nav_msgs/Path); null on a route over "
                                                 "several levels, where each leg has its own.")
    legs: list[Leg] = Field(description="On a route over several levels: one leg per level, in driving order, "
                                        "each with its own paths. Empty on a one-level route (the top-level "
                                        "paths are the route; legs never repeat them).")
    transitions: list[Transition] = Field(default_factory=list, description="Between consecutive legs: "
                                          "`transitions[i]` joins `legs[i]` to `legs[i + 1]` (empty on one level).")
    level_scores: dict[str, float] | None = Field(None, description="On a site with a site file: the goal's best "
                                                  "coarse score on every level (the best level holds the goal).")
    site_version: int | None = Field(None, description="Version of the site file the route used (null without one).")
    scores: dict[str, float]
    timing_ms: Timing
    map_version: int | None = Field(description="Version of the served map (null from `lamp query` on a bundle).")
    encoder: str
    simulated: bool = Field(description="The map was built from a simulated sensor.")
    node_scores: list[float] | None = None


# ---------------------------------------------------------------------- sites
class Bounds(BaseModel):
    min: Point
    max: Point


class LevelPublic(BaseModel):
    level_name: str
    elevation_m: float
    bounds: Bounds | None
    node_count: int
    edge_count: int
    encoder: str
    embedding_dim: int
    bundle_version: int
    simulated: bool
    map_id: str
    sha256: str
    loaded: bool = Field(description="The map is in memory and answers queries.")
    updated_at: UtcDateTime


class SitePublic(BaseModel):
    site_id: str
    levels: list[LevelPublic]
    simulated: bool
    site_version: int | None = Field(None, description="Version of the site's site file (null: none imported; "
                                                       "queries then stay on their start level).")
    transitions: list[dict[str, Any]] = Field(default_factory=list, description="Lifts, stairs and ramps of the "
                                              "site file: `{type, id, levels, doors | ends, ...}`.")


class SitesPublic(BaseModel):
    data: list[SitePublic]
    count: int


class NodePublic(BaseModel):
    node_id: int
    level_name: str
    pose: Pose = Field(deprecated=True, description="Deprecated (v1 keeps it): the node's camera pose, the same "
                                                    "as `camera_pose`; in query answers `pose` means base_link.")
    base_pose: Pose = Field(description="REP 103 base_link pose at the level's ground height, heading `yaw` (as "
                                        "`pose` in query answers).")
    camera_pose: Pose = Field(description="Camera pose T_map_camera (OpenCV optical axes), as stored.")
    yaw: float
    scores: dict[str, float]


class NodesPublic(BaseModel):
    site_id: str
    level_name: str
    count: int = Field(description="Total number of nodes on the level.")
    offset: int
    limit: int
    data: list[NodePublic]


class EdgePublic(BaseModel):
    u: int
    v: int
    length_m: float
    polyline: list[Point]


class EdgesPublic(BaseModel):
    site_id: str
    level_name: str
    count: int
    offset: int
    limit: int
    data: list[EdgePublic]


class HeatmapPublic(BaseModel):
    site_id: str
    level_name: str
    encoder: str
    height_m: float
    resolution_m: float
    xs: list[float] = Field(description="Cell centres along x (m), W values.")
    ys: list[float] = Field(description="Cell centres along y (m), H values.")
    sims: list[list[float]] = Field(description="[H][W] best cosine over headings; row i is ys[i].")
    min: float
    max: float
    map_version: int
    simulated: bool


# ---------------------------------------------------------------------- admin
class MapImportPath(_Strict):
    """Import a bundle directory that is already on the server (inside ``LAMP_DATA_DIR``)."""

    path: str = Field(..., min_length=1, max_length=4096)


class MapPublic(BaseModel):
    site_id: str
    level_name: str
    version: int
    sha256: str
    map_id: str
    bundle_path: str
    encoder: str
    embedding_dim: int
    elevation_m: float
    node_count: int
    edge_count: int
    simulated: bool
    loaded: bool
    created_at: UtcDateTime
    updated_at: UtcDateTime
    lineage: dict[str, Any] | None = Field(
        None, description="What this version was updated from (`lamp update` or the admin update upload): "
                          "`parent` (map_id, bundle_sha256, version, created), `capture_sha256`, `capture_poses`, "
                          "`updated` (UTC), `updates` (how many in a row) and `history` (the earlier updates); "
                          "null for a map built from one capture.")


class MapsPublic(BaseModel):
    data: list[MapPublic]
    count: int


class Problem(BaseModel):
    """RFC 9457 problem details (``application/problem+json``)."""

    type: str
    title: str
    status: int
    detail: str
    instance: str | None = None
    code: str
    errors: list[dict[str, str]] | None = None
    request_id: str | None = None

"""Request and response models of the HTTP API (JSON, snake_case, ROS message shapes).

Poses follow ``geometry_msgs/Pose``: ``{"position": {"x","y","z"}, "orientation": {"x","y","z","w"}}``
in the site's ``map`` frame (REP 103/105: right-handed, z up, metres). Quaternions are
always objects, never bare arrays. Every pose in a response carries ``level_name`` and
``yaw`` (rad, counter-clockwise from +x).

Which body frame a pose's orientation describes is part of its name:

* ``pose`` of goals, candidates, graph nodes and fine-path poses: the **camera** pose
  ``T_map_camera`` with OpenCV optical axes (z forward, x right, y down), as stored in the map;
* ``base_pose`` of the goal and ``pose`` of coarse-path waypoints: a REP 103 **base_link**
  orientation (x forward, z up) with the same heading — what Nav2 ``NavigateToPose`` /
  ``NavigateThroughPoses`` expect.
"""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator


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
class Goal(_Strict):
    """What to look for: exactly one of ``text``, ``embedding`` or ``image``."""

    text: str | None = Field(None, description="Natural-language goal, embedded with the map's encoder.")
    embedding: list[float] | None = Field(
        None, description="A goal embedding of the map's dimension (normalised by the service).")
    image: str | None = Field(
        None, description="Base64 image (PNG/JPEG); only on maps whose encoder embeds images (open_clip).")


class StartPose(_Strict):
    """A start pose: ``position`` with either ``orientation`` (quaternion) or ``yaw`` (rad)."""

    position: Point
    orientation: Quaternion | None = None
    yaw: float | None = Field(None, description="Heading (rad, CCW from +x), instead of `orientation`.")

    @model_validator(mode="after")
    def _one_rotation(self) -> "StartPose":
        if (self.orientation is None) == (self.yaw is None):
            raise ValueError("give exactly one of 'orientation' (quaternion) or 'yaw' (rad)")
        return self


class Start(_Strict):
    """Where the robot is, in the ``map`` frame: ``pose`` (``position`` + ``orientation`` or
    ``yaw``), or ``position`` + ``yaw`` directly."""

    level_name: str | None = Field(None, description="Level (floor) of the start; optional on one-level sites.")
    frame_id: str = Field("map", description="Must be 'map' (REP 105): poses in 'odom' drift.")
    pose: StartPose | None = None
    position: Point | None = None
    yaw: float | None = Field(None, description="Heading (rad, CCW from +x), with `position`.")
    orientation_frame: Literal["base_link", "camera"] = Field(
        "base_link", description="Whether `pose.orientation` is a REP 103 body (x forward, z up) or an "
                                 "OpenCV camera (z forward) orientation.")

    @model_validator(mode="after")
    def _one_form(self) -> "Start":
        if self.pose is not None and (self.position is not None or self.yaw is not None):
            raise ValueError("give either 'pose' or 'position' + 'yaw', not both")
        if self.pose is None:
            if self.position is None:
                raise ValueError("missing 'pose' (or 'position' + 'yaw')")
            if self.yaw is None:
                raise ValueError("'position' needs 'yaw' (rad); or send 'pose' with an orientation")
        return self


class QueryOptions(_Strict):
    """Planner options; omitted ones take the map's defaults (``PlannerConfig``)."""

    top_k: int = Field(5, ge=1, description="Number of candidate goals returned (distinct places).")
    fine: bool = Field(True, description="Run the fine stage (pose refinement by Adam).")
    lambda_dist: float | None = Field(None, ge=0, description="Distance penalty of the fine stage (paper: 5).")
    n_candidates: int | None = Field(None, ge=1, le=4096, description="Candidate poses of the fine stage.")
    candidate_radius_m: float | None = Field(None, gt=0, le=100, description="Radius of fine candidates (m).")
    refine_steps: int | None = Field(None, ge=0, le=500, description="Adam steps of the fine stage.")
    max_offset_from_visited_m: float | None = Field(
        None, ge=0, le=100, description="How far (m) the refined goal may be from a visited position.")
    candidate_separation_m: float | None = Field(None, ge=0, le=1000,
                                                 description="Minimum distance (m) between top-k candidates.")
    seed: int | None = Field(None, ge=0, description="Seed of fine-stage sampling (queries are deterministic).")
    return_node_scores: bool = Field(False, description="Include the cosine of every graph node (`node_scores`).")

    def planner_kwargs(self) -> dict:
        keys = ("fine", "lambda_dist", "n_candidates", "candidate_radius_m", "refine_steps",
                "max_offset_from_visited_m", "candidate_separation_m", "seed")
        return {k: getattr(self, k) for k in keys if getattr(self, k) is not None}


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


# ---------------------------------------------------------------------- query response
class PoseOnLevel(BaseModel):
    level_name: str
    pose: Pose
    yaw: float = Field(description="Heading (rad, CCW from +x).")


class GoalOut(BaseModel):
    level_name: str
    pose: Pose = Field(description="Camera pose T_map_camera (OpenCV optical axes) that looks at the goal.")
    base_pose: Pose = Field(description="Same position, REP 103 base_link orientation (heading `yaw`).")
    yaw: float
    score: float = Field(description="Cosine similarity of the field's mean direction to the goal.")
    kappa: float = Field(description="vMF concentration of the field at the goal (certainty).")
    mean_cosine: float | None = Field(None, description="Expected cosine A_d(kappa) under the vMF.")
    node_id: int = Field(description="Graph node the coarse stage chose.")


class CandidateOut(BaseModel):
    node_id: int
    level_name: str
    pose: Pose
    yaw: float
    score: float
    kappa: float


class PathNode(BaseModel):
    node_id: int
    level_name: str
    pose: Pose
    yaw: float


class CoarsePath(BaseModel):
    level_name: str
    nodes: list[PathNode] = Field(description="Graph nodes of the A* route, start node first.")
    waypoints: list[PoseOnLevel] = Field(
        description="Traversed polyline from the start through the route (base_link headings along "
                    "the path), ready for NavigateThroughPoses.")
    length_m: float


class FinePath(BaseModel):
    level_name: str
    poses: list[PoseOnLevel] = Field(description="Camera poses from the coarse goal node to the refined goal.")
    length_m: float


class Timing(BaseModel):
    text_embed: float
    coarse: float
    fine: float
    total: float


class QueryResponse(BaseModel):
    query_id: str
    site_id: str
    level_name: str
    frame_id: str = "map"
    goal: GoalOut
    candidates: list[CandidateOut]
    coarse_path: CoarsePath
    fine_path: FinePath
    scores: dict[str, float]
    timing_ms: Timing
    map_version: int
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


class SitesPublic(BaseModel):
    data: list[SitePublic]
    count: int


class NodePublic(BaseModel):
    node_id: int
    level_name: str
    pose: Pose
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

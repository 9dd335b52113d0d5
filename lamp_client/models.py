"""Typed views of the service's answers (``POST /v1/query``, ``GET /v1/sites``).

The field names mirror the service's OpenAPI schemas (``QueryResponse``, ``SitePublic``; a test
checks them against ``/openapi.json``). Unknown fields are kept (``extra="allow"``): the service
adds fields within ``/v1``, and an older client must still read a newer answer.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict


class _Open(BaseModel):
    model_config = ConfigDict(extra="allow")


class Point(_Open):
    x: float
    y: float
    z: float = 0.0


class Quaternion(_Open):
    x: float
    y: float
    z: float
    w: float


class Pose(_Open):
    """``geometry_msgs/Pose``."""

    position: Point
    orientation: Quaternion


class Time(_Open):
    sec: int
    nanosec: int


class Header(_Open):
    frame_id: str = "map"
    stamp: Time | None = None


class PoseStamped(_Open):
    """``geometry_msgs/PoseStamped``."""

    header: Header
    pose: Pose


class NavPath(_Open):
    """``nav_msgs/Path``: via-points for Nav2 ``FollowPath`` / ``NavigateThroughPoses``."""

    header: Header
    poses: list[PoseStamped]


class PoseOnLevel(_Open):
    level_name: str
    pose: Pose
    """REP 103 base_link pose at the level's ground height."""
    yaw: float


class PlacedPose(PoseOnLevel):
    camera_pose: Pose
    """Camera pose T_map_camera (OpenCV optical axes)."""


class Goal(PlacedPose):
    score: float
    kappa: float
    mean_cosine: float | None = None
    node_id: int


class Candidate(PlacedPose):
    node_id: int
    score: float
    kappa: float


class PathNode(PlacedPose):
    node_id: int


class CoarsePath(_Open):
    level_name: str
    nodes: list[PathNode]
    waypoints: list[PoseOnLevel]
    length_m: float


class FinePath(_Open):
    level_name: str
    poses: list[PlacedPose]
    length_m: float


class Leg(_Open):
    level_name: str
    elevation_m: float
    coarse_path: CoarsePath
    fine_path: FinePath | None = None
    nav_path: NavPath


class Start(PoseOnLevel):
    node_id: int
    distance_to_graph_m: float


class Answer(_Open):
    """The answer to ``POST /v1/query`` (docs/api.md documents every field)."""

    query_id: str
    site_id: str
    level_name: str
    frame_id: str = "map"
    found: bool
    confidence: float | None = None
    start: Start
    goal: Goal
    candidates: list[Candidate]
    coarse_path: CoarsePath
    fine_path: FinePath
    nav_path: NavPath
    legs: list[Leg]
    scores: dict[str, float]
    timing_ms: dict[str, float]
    map_version: int | None = None
    encoder: str
    simulated: bool
    node_scores: list[float] | None = None


class SiteLevel(_Open):
    level_name: str
    elevation_m: float
    bounds: dict[str, Point] | None = None
    node_count: int
    edge_count: int
    encoder: str
    embedding_dim: int
    simulated: bool
    loaded: bool


class Site(_Open):
    site_id: str
    levels: list[SiteLevel]
    simulated: bool


def problem_of(body: Any) -> dict[str, Any]:
    """An RFC 9457 problem body as a dict (``{}`` when the body is not one)."""
    return body if isinstance(body, dict) and "status" in body and "code" in body else {}

"""Typed views of the service's answers (``POST /v1/query``, ``GET /v1/sites``).

Field names mirror the service's OpenAPI schemas (``QueryResponse``, ``SitePublic``; a test checks
them against ``/openapi.json``). Unknown fields are kept (``extra="allow"``): the service adds fields
within ``/v1``, and an older client must still read a newer answer.

Both answer shapes are read:

- shape 2 (service 0.2.0, ``detail: "lean"`` by default): on a one-level answer ``legs`` is empty and
  the route is the top-level ``coarse_path``/``fine_path``/``nav_path``; on a multi-level answer
  those are null and ``legs`` carries each level's paths. ``coarse_path`` has ``node_ids``
  (``nodes`` only with ``detail: "full"``); ``candidates`` is null unless ``detail: "full"``.
- shape 1 (service 0.1.0): ``legs`` always present (a copy of the top level on a one-level answer),
  top-level paths always present (the goal level's on a multi-level answer), ``coarse_path.nodes``.

Use :func:`lamp_client.legs_of` / :func:`lamp_client.to_nav2_legs` rather than reading either
shape by hand.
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
    """``nav_msgs/Path``: via-points for Nav2 ``NavigateThroughPoses`` (the last one is the leg's end)."""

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
    node_id: int | None = None


class Candidate(PlacedPose):
    node_id: int | None = None
    score: float
    kappa: float


class PathNode(PlacedPose):
    node_id: int


class CoarsePath(_Open):
    level_name: str
    node_ids: list[int] | None = None
    """Shape 2: the graph nodes of the route, start first."""
    nodes: list[PathNode] | None = None
    """Shape 1, and shape 2 with ``detail: "full"``: the placed nodes."""
    waypoints: list[PoseOnLevel]
    length_m: float


class FinePath(_Open):
    level_name: str
    poses: list[PlacedPose]
    length_m: float


class Leg(_Open):
    """The route on one level: one Nav2 ``NavigateThroughPoses`` goal."""

    level_name: str
    elevation_m: float | None = None
    coarse_path: CoarsePath | None = None
    fine_path: FinePath | None = None
    """On the goal level's leg only."""
    nav_path: NavPath | None = None
    length_m: float | None = None


class DoorPose(_Open):
    """Where the robot stands at a lift door or a stair end (``base_link`` in ``map``)."""

    x: float
    y: float
    yaw: float


class Transition(_Open):
    """The ride between ``legs[i]`` (ends at ``from_pose`` on ``from_level``) and ``legs[i + 1]``
    (starts at ``to_pose`` on ``to_level``)."""

    type: str
    """``lift``, ``stairs`` or ``ramp`` (a plain string: a newer service may add kinds)."""
    id: str
    from_level: str
    to_level: str
    cost_m: float | None = None
    from_pose: DoorPose
    to_pose: DoorPose


class Start(PoseOnLevel):
    node_id: int | None = None
    distance_to_graph_m: float | None = None


class Timing(_Open):
    text_embed: float | None = None
    coarse: float | None = None
    fine: float | None = None
    total: float | None = None


class Answer(_Open):
    """The answer to ``POST /v1/query`` (docs/api.md documents every field)."""

    query_id: str
    site_id: str
    level_name: str
    """The goal's level."""
    frame_id: str = "map"
    detail: str | None = None
    """``lean`` (default) or ``full``; absent from shape-1 answers."""
    found: bool
    confidence: float | None = None
    start: Start
    goal: Goal
    candidates: list[Candidate] | None = None
    coarse_path: CoarsePath | None = None
    fine_path: FinePath | None = None
    nav_path: NavPath | None = None
    legs: list[Leg] = []
    transitions: list[Transition] = []
    level_scores: dict[str, float] | None = None
    site_version: int | None = None
    scores: dict[str, float] = {}
    timing_ms: Timing | None = None
    map_version: int | None = None
    encoder: str | None = None
    simulated: bool | None = None
    node_scores: list[float] | None = None


class Bounds(_Open):
    min: Point
    max: Point


class SiteLevel(_Open):
    level_name: str
    elevation_m: float
    bounds: Bounds | None = None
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

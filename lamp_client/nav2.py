"""From an answer to Nav2 messages, without ROS installed: plain dicts in the shape of
``geometry_msgs/PoseStamped`` (rosbridge JSON), and a filler for real ``rclpy`` messages.

The example node (``examples/nav2_goal_node``) builds its ``NavigateThroughPoses`` goal with
``to_nav2`` + ``fill_message``; they are tested here with stand-in message classes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from .models import Answer


def to_nav2(answer: Answer | Mapping[str, Any], leg: int | None = None) -> list[dict[str, Any]]:
    """The ``geometry_msgs/PoseStamped`` list to drive: the answer's ``nav_path.poses`` (via-points
    in ``map``, base_link headings along the path, the last one the goal), or those of
    ``legs[leg]`` (one Nav2 ``NavigateThroughPoses`` per level on multi-level routes)."""
    d = answer.model_dump(mode="json") if isinstance(answer, Answer) else dict(answer)
    path = d["nav_path"] if leg is None else d["legs"][leg]["nav_path"]
    return [{"header": dict(p["header"]), "pose": p["pose"]} for p in path["poses"]]


def pose_stamped_start(x: float, y: float, yaw: float, *, z: float = 0.0, level_name: str | None = None,
                       sec: int = 0, nanosec: int = 0) -> dict[str, Any]:
    """A start as a ``geometry_msgs/PoseStamped`` in ``map`` (base_link heading ``yaw``, rad)."""
    start: dict[str, Any] = {
        "header": {"frame_id": "map", "stamp": {"sec": int(sec), "nanosec": int(nanosec)}},
        "pose": {"position": {"x": float(x), "y": float(y), "z": float(z)},
                 "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}},
    }
    if level_name is not None:
        start["level_name"] = level_name
    return start


def fill_message(msg: Any, data: Mapping[str, Any]) -> Any:
    """Copy ``data`` into a ROS message object field by field (nested dicts into nested
    messages), e.g. ``fill_message(PoseStamped(), pose_dict)``; returns ``msg``. A key the
    message has no field for raises AttributeError (ROS 2 messages use ``__slots__``)."""
    for key, value in data.items():
        if not hasattr(msg, key):
            raise AttributeError(f"{type(msg).__name__} has no field {key!r}")
        if isinstance(value, Mapping):
            fill_message(getattr(msg, key), value)
        else:
            setattr(msg, key, value)
    return msg

"""From an answer to Nav2 goals, without ROS installed: plain dicts in the shape of the ROS 2
messages (rosbridge JSON), a leg walker for multi-level routes, and a filler for real ``rclpy``
messages.

- :func:`legs_of`: the answer's legs in driving order, in either answer shape (a one-level answer
  is one leg made of its top-level paths).
- :func:`to_nav2_legs`: per leg, the ``geometry_msgs/PoseStamped`` list to drive and the
  :class:`~lamp_client.models.Transition` (lift, stairs) to take after it.
- :func:`to_nav2`: one leg's poses in the ``NavigateThroughPoses.Goal.poses`` shape of a ROS 2
  distribution: a ``PoseStamped`` list up to Jazzy, a ``nav_msgs/Goals`` from Kilted on.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

from .models import Answer, Leg, Transition

# NavigateThroughPoses.Goal.poses: geometry_msgs/PoseStamped[] up to Jazzy; nav_msgs/Goals from Kilted.
GOAL_SHAPES = {"humble": "list", "iron": "list", "jazzy": "list", "kilted": "goals", "lyrical": "goals",
               "rolling": "goals"}


def _answer(answer: Answer | Mapping[str, Any]) -> Answer:
    return answer if isinstance(answer, Answer) else Answer.model_validate(answer)


def legs_of(answer: Answer | Mapping[str, Any]) -> list[Leg]:
    """The legs to drive, in order: ``legs`` when there are any, else the top-level paths as one leg
    (a one-level answer of shape 2). Raises ValueError when a leg has no ``nav_path``."""
    a = _answer(answer)
    legs = list(a.legs) or [Leg(level_name=a.level_name, coarse_path=a.coarse_path, fine_path=a.fine_path,
                                nav_path=a.nav_path)]
    for i, leg in enumerate(legs):
        if leg.nav_path is None or not leg.nav_path.poses:
            raise ValueError(f"leg {i} ({leg.level_name}) of answer {a.query_id} has no nav_path poses")
    return legs


@dataclass(frozen=True)
class NavLeg:
    """One leg to drive: ``poses`` (``geometry_msgs/PoseStamped`` dicts, the last one the leg's end:
    a lift door, a stair end, or the goal) and the ``transition`` to take after it (None on the last)."""

    index: int
    count: int
    level_name: str
    elevation_m: float | None
    poses: list[dict[str, Any]]
    transition: Transition | None

    @property
    def last(self) -> bool:
        return self.index == self.count - 1


def to_nav2_legs(answer: Answer | Mapping[str, Any], *, stamp: Mapping[str, int] | None = None) -> Iterator[NavLeg]:
    """Walk the route leg by leg (see :class:`NavLeg`). ``stamp`` (``{sec, nanosec}``, e.g. the
    robot's clock) replaces the answer's header stamps. Raises ValueError when the transitions do
    not join the legs (``transitions[i]`` goes from ``legs[i]``'s level to ``legs[i + 1]``'s)."""
    a = _answer(answer)
    legs = legs_of(a)
    trans = list(a.transitions)
    if len(trans) != len(legs) - 1:
        raise ValueError(f"{len(legs)} legs need {len(legs) - 1} transitions, the answer has {len(trans)}")
    for i, t in enumerate(trans):
        if (t.from_level, t.to_level) != (legs[i].level_name, legs[i + 1].level_name):
            raise ValueError(f"transition {i} ({t.id}: {t.from_level} -> {t.to_level}) does not join legs "
                             f"{legs[i].level_name} -> {legs[i + 1].level_name}")
    for i, leg in enumerate(legs):
        yield NavLeg(i, len(legs), leg.level_name, leg.elevation_m, _poses(leg, stamp),
                     trans[i] if i < len(trans) else None)


def _poses(leg: Leg, stamp: Mapping[str, int] | None) -> list[dict[str, Any]]:
    out = []
    for p in leg.nav_path.poses:
        header = p.header.model_dump(mode="json")
        if stamp is not None:
            header["stamp"] = {"sec": int(stamp["sec"]), "nanosec": int(stamp["nanosec"])}
        out.append({"header": header, "pose": p.pose.model_dump(mode="json", include={"position", "orientation"})})
    return out


def goal_poses(poses: list[dict[str, Any]], distro: str = "humble") -> list[dict[str, Any]] | dict[str, Any]:
    """``NavigateThroughPoses.Goal.poses`` for ``distro``: the list itself (Humble, Iron, Jazzy), or
    a ``nav_msgs/Goals`` ``{header, goals}`` (Kilted and later)."""
    shape = GOAL_SHAPES.get(distro.lower())
    if shape is None:
        raise ValueError(f"unknown ROS 2 distribution {distro!r} (known: {', '.join(GOAL_SHAPES)})")
    if shape == "list":
        return poses
    header = dict(poses[0]["header"]) if poses else {"frame_id": "map", "stamp": {"sec": 0, "nanosec": 0}}
    return {"header": header, "goals": poses}


def to_nav2(answer: Answer | Mapping[str, Any], leg: int | None = None, *, distro: str = "humble",
            stamp: Mapping[str, int] | None = None) -> list[dict[str, Any]] | dict[str, Any]:
    """The poses of one leg (``leg``; on a one-level answer it may be omitted) as
    ``NavigateThroughPoses.Goal.poses`` of ``distro`` (:func:`goal_poses`). A multi-level answer
    without ``leg`` raises ValueError: drive it with :func:`to_nav2_legs`, a goal per leg."""
    legs = list(to_nav2_legs(answer, stamp=stamp))
    if leg is None:
        if len(legs) > 1:
            raise ValueError(f"a {len(legs)}-level route: drive it leg by leg (to_nav2_legs)")
        leg = 0
    return goal_poses(legs[leg].poses, distro)


def door_pose(door: Any, *, z: float = 0.0, stamp: Mapping[str, int] | None = None) -> dict[str, Any]:
    """A transition's ``from_pose``/``to_pose`` (``{x, y, yaw}``) as a ``PoseStamped`` dict in ``map``."""
    d = door.model_dump() if hasattr(door, "model_dump") else dict(door)
    st = dict(stamp) if stamp is not None else {"sec": 0, "nanosec": 0}
    return pose_stamped_start(d["x"], d["y"], d["yaw"], z=z, sec=st["sec"], nanosec=st["nanosec"])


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


def fill_message(msg: Any, data: Mapping[str, Any], item_types: Mapping[str, Any] | None = None) -> Any:
    """Copy ``data`` into a ROS message object field by field (nested dicts into nested messages),
    e.g. ``fill_message(PoseStamped(), pose_dict)``; returns ``msg``. A list of dicts under a key of
    ``item_types`` becomes a list of messages of that class (``{"goals": PoseStamped}`` for a
    ``nav_msgs/Goals``). A key the message has no field for raises AttributeError."""
    item_types = item_types or {}
    for key, value in data.items():
        if not hasattr(msg, key):
            raise AttributeError(f"{type(msg).__name__} has no field {key!r}")
        if isinstance(value, Mapping):
            fill_message(getattr(msg, key), value, item_types)
        elif isinstance(value, list) and key in item_types:
            setattr(msg, key, [fill_message(item_types[key](), v, item_types) for v in value])
        else:
            setattr(msg, key, value)
    return msg

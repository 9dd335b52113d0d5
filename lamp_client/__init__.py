"""A Python client for the LAMP service, for fleet and robot code: ``httpx``, ``pydantic`` and
``stamina`` only (none of the service's dependencies). Install with ``pip install ./lamp_client``.

>>> from lamp_client import LampClient, to_nav2_legs
>>> with LampClient("http://127.0.0.1:8000") as lamp:
...     answer = lamp.query("sim-small", text="a bench", start={"position": {"x": 30, "y": 8}, "yaw": 0})
...     for leg in to_nav2_legs(answer):   # one Nav2 NavigateThroughPoses per level
...         drive(leg.poses)               # geometry_msgs/PoseStamped dicts
...         if leg.transition:             # a lift or stairs to the next level
...             ride(leg.transition)

Poses follow the service (docs/api.md): ``pose`` is a REP 103 ``base_link`` pose at ground
height in the ``map`` frame; ``camera_pose`` is the optical pose the map scored.
"""

from ._version import __version__
from .client import USER_AGENT, AsyncLampClient, LampApiError, LampClient
from .models import Answer, Leg, Site, SiteLevel, Transition
from .nav2 import (GOAL_SHAPES, NavLeg, door_pose, fill_message, goal_poses, legs_of, pose_stamped_start, to_nav2,
                   to_nav2_legs)
from .retry import RetryEvent, RetryPolicy, retry_after_seconds

__all__ = ["Answer", "AsyncLampClient", "GOAL_SHAPES", "Leg", "LampApiError", "LampClient", "NavLeg", "RetryEvent",
           "RetryPolicy", "Site", "SiteLevel", "Transition", "USER_AGENT", "__version__", "door_pose", "fill_message",
           "goal_poses", "legs_of", "pose_stamped_start", "retry_after_seconds", "to_nav2", "to_nav2_legs"]

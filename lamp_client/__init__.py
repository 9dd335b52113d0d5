"""A Python client for the LAMP service, for fleet code: ``httpx`` + ``pydantic`` only (none of
the service's dependencies).

>>> from lamp_client import LampClient, to_nav2
>>> with LampClient("http://127.0.0.1:8000") as lamp:
...     answer = lamp.query("sim-small", text="a bench", start={"position": {"x": 30, "y": 8}, "yaw": 0})
...     poses = to_nav2(answer)  # geometry_msgs/PoseStamped dicts for NavigateThroughPoses

Poses follow the service (docs/api.md): ``pose`` is a REP 103 ``base_link`` pose at ground
height in the ``map`` frame; ``camera_pose`` is the optical pose the map scored.
"""

from .client import LampApiError, LampClient
from .models import Answer, Site, SiteLevel
from .nav2 import fill_message, pose_stamped_start, to_nav2

__all__ = ["Answer", "LampApiError", "LampClient", "Site", "SiteLevel", "fill_message", "pose_stamped_start",
           "to_nav2"]

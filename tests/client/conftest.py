"""tests/client: lamp_client and the ROS 2 package ros2/lamp_nav2 (its plain-Python parts)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "ros2" / "lamp_nav2"))

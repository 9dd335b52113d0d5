"""lamp_client without a server: it imports without the service's dependencies, Retry-After
parsing, and the message building the example rclpy node shares with it."""

from __future__ import annotations

import json
import math
import subprocess
import sys

from lamp_client import fill_message, pose_stamped_start, to_nav2
from lamp_client.client import retry_after_seconds


def test_imports_without_server_dependencies():
    code = ("import sys, lamp_client; bad = [m for m in ('fastapi', 'torch', 'numpy', 'lamp_core', 'app', "
            "'sqlalchemy', 'viser', 'uvicorn') if m in sys.modules]; print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.replace("'", '"')) == []


def test_retry_after_forms():
    assert retry_after_seconds("5") == 5.0
    assert retry_after_seconds("Wed, 21 Oct 2015 07:28:00 GMT", now=1445412470.0) == 10.0
    assert retry_after_seconds(None) is None and retry_after_seconds("soon") is None


# Stand-ins for rclpy message classes: __slots__ fields, nested messages default-constructed.
class _Msg:
    __slots__: tuple[str, ...] = ()

    def __init__(self):
        for f, t in self._fields.items():
            setattr(self, f, t() if isinstance(t, type) and issubclass(t, _Msg) else t)


class Time(_Msg):
    __slots__ = ("sec", "nanosec")
    _fields = {"sec": 0, "nanosec": 0}


class Header(_Msg):
    __slots__ = ("stamp", "frame_id")
    _fields = {"stamp": Time, "frame_id": ""}


class Point(_Msg):
    __slots__ = ("x", "y", "z")
    _fields = {"x": 0.0, "y": 0.0, "z": 0.0}


class Quaternion(_Msg):
    __slots__ = ("x", "y", "z", "w")
    _fields = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


class Pose(_Msg):
    __slots__ = ("position", "orientation")
    _fields = {"position": Point, "orientation": Quaternion}


class PoseStamped(_Msg):
    __slots__ = ("header", "pose")
    _fields = {"header": Header, "pose": Pose}


def _answer() -> dict:
    hdr = {"frame_id": "map", "stamp": {"sec": 17, "nanosec": 5}}
    pts = [(1.0, 0.0, 0.0), (2.0, 0.0, math.pi / 2), (2.0, 1.5, math.pi / 2)]
    poses = [{"header": hdr, "pose": {"position": {"x": x, "y": y, "z": 0.0},
                                      "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(a / 2), "w": math.cos(a / 2)}}}
             for x, y, a in pts]
    return {"nav_path": {"header": hdr, "poses": poses}, "legs": [{"nav_path": {"header": hdr, "poses": poses}}]}


def test_to_nav2_and_fill_message():
    poses = to_nav2(_answer())
    msgs = [fill_message(PoseStamped(), p) for p in poses]
    assert [m.pose.position.x for m in msgs] == [1.0, 2.0, 2.0]
    assert msgs[1].header.frame_id == "map" and msgs[1].header.stamp.sec == 17 and msgs[1].header.stamp.nanosec == 5
    assert math.isclose(2 * math.atan2(msgs[2].pose.orientation.z, msgs[2].pose.orientation.w), math.pi / 2)
    assert to_nav2(_answer(), leg=0) == poses
    try:
        fill_message(PoseStamped(), {"header": {"frame": "map"}})
    except AttributeError as e:
        assert "frame" in str(e)
    else:
        raise AssertionError("an unknown field must fail")


def test_pose_stamped_start():
    s = pose_stamped_start(3.0, 4.0, math.pi, level_name="L2")
    assert s["header"]["frame_id"] == "map" and s["level_name"] == "L2"
    q = s["pose"]["orientation"]
    assert math.isclose(q["z"], 1.0) and abs(q["w"]) < 1e-12
    msg = fill_message(PoseStamped(), {k: v for k, v in s.items() if k != "level_name"})
    assert msg.pose.position.y == 4.0

"""lamp_client's Nav2 side without ROS: the leg walker on both answer shapes, each distribution's
NavigateThroughPoses goal checked as a real message of the ROS 2 type store (rosbags, CDR round
trip), the filler for rclpy messages, and starts."""

from __future__ import annotations

import copy
import math

import pytest

from lamp_client import Answer, fill_message, legs_of, pose_stamped_start, to_nav2, to_nav2_legs
from lamp_client.nav2 import door_pose, goal_poses
from lamp_answers import shape1, shape2_multi, shape2_one
from ros_shapes import NTP_GOAL, roundtrip
from ros_stubs import Goals, PoseStamped  # rclpy-like messages: __slots__, nested defaults


@pytest.mark.parametrize("shape", ["2", "1"])
def test_walker_drives_each_level_in_order_with_the_transition_after_it(shape):
    a = shape2_multi() if shape == "2" else shape1(shape2_multi())
    legs = list(to_nav2_legs(Answer.model_validate(a), stamp={"sec": 42, "nanosec": 7}))
    assert [lg.level_name for lg in legs] == ["L1", "L2", "L3"] and [lg.index for lg in legs] == [0, 1, 2]
    assert [(lg.transition.type, lg.transition.to_level) if lg.transition else None for lg in legs] == \
        [("stairs", "L2"), ("lift", "L3"), None]
    assert legs[-1].last and not legs[0].last
    # Each leg's poses are that level's (z at its elevation), the last one at the transition's door.
    for lg, src in zip(legs, a["legs"]):
        assert [p["pose"] for p in lg.poses] == [p["pose"] for p in src["nav_path"]["poses"]]
        assert {p["pose"]["position"]["z"] for p in lg.poses} == {src["elevation_m"]}
        assert all(p["header"] == {"frame_id": "map", "stamp": {"sec": 42, "nanosec": 7}} for p in lg.poses)
        if lg.transition:
            end = lg.poses[-1]["pose"]["position"]
            assert (end["x"], end["y"]) == (lg.transition.from_pose.x, lg.transition.from_pose.y)
    assert legs[-1].poses[-1]["pose"] == a["goal"]["pose"]
    # The top-level paths of shape 1 (the goal level's) are never what the walker sends for L1.
    assert legs[0].poses[0]["pose"]["position"]["x"] == 1.0


@pytest.mark.parametrize("shape", ["2", "1"])
def test_one_level_answer_is_one_leg(shape):
    a = shape2_one() if shape == "2" else shape1(shape2_one())
    (lg,) = to_nav2_legs(a)
    assert lg.level_name == "L1" and lg.transition is None and lg.poses[-1]["pose"] == a["goal"]["pose"]
    assert lg.poses[0]["header"]["stamp"] == {"sec": 1700000000, "nanosec": 5}  # the answer's when not restamped
    assert to_nav2(a) == to_nav2(a, leg=0) == lg.poses
    assert len(legs_of(a)) == 1


def test_multi_level_needs_a_leg_and_transitions_must_join():
    a = shape2_multi()
    with pytest.raises(ValueError, match="leg by leg"):
        to_nav2(a)
    assert to_nav2(a, leg=1)[0]["pose"]["position"]["z"] == 4.0
    bad = copy.deepcopy(a)
    bad["transitions"][1]["from_level"] = "L1"
    with pytest.raises(ValueError, match="does not join"):
        list(to_nav2_legs(bad))
    bad = copy.deepcopy(a)
    bad["transitions"].pop()
    with pytest.raises(ValueError, match="need 2 transitions"):
        list(to_nav2_legs(bad))
    bad = copy.deepcopy(a)
    bad["legs"][1]["nav_path"] = None
    with pytest.raises(ValueError, match="no nav_path"):
        list(to_nav2_legs(bad))


@pytest.mark.parametrize("distro", ["humble", "jazzy", "kilted"])
def test_goal_shape_of_each_distribution_is_a_real_message(distro):
    a = shape2_multi()
    for lg in to_nav2_legs(a, stamp={"sec": 3, "nanosec": 4}):
        msg = roundtrip(distro, NTP_GOAL, {"poses": goal_poses(lg.poses, distro), "behavior_tree": ""})
        poses = msg.poses.goals if distro == "kilted" else msg.poses
        assert [p.pose.position.x for p in poses] == [p["pose"]["position"]["x"] for p in lg.poses]
        assert all(p.header.frame_id == "map" and p.header.stamp.sec == 3 for p in poses)
        if distro == "kilted":
            assert msg.poses.header.frame_id == "map" and msg.poses.header.stamp.nanosec == 4
    with pytest.raises(ValueError, match="unknown ROS 2 distribution"):
        goal_poses([], "melodic")


def test_door_pose_and_start_are_pose_stamped():
    t = shape2_multi()["transitions"][1]
    d = door_pose(t["to_pose"], z=8.0, stamp={"sec": 1, "nanosec": 2})
    assert roundtrip("jazzy", "geometry_msgs/msg/PoseStamped", d).pose.position.z == 8.0
    s = pose_stamped_start(3.0, 4.0, math.pi, level_name="L2")
    assert s["header"]["frame_id"] == "map" and s["level_name"] == "L2"
    q = s["pose"]["orientation"]
    assert math.isclose(q["z"], 1.0) and abs(q["w"]) < 1e-12
    m = roundtrip("humble", "geometry_msgs/msg/PoseStamped", {k: v for k, v in s.items() if k != "level_name"})
    assert m.pose.position.y == 4.0


def test_fill_message_lists_and_unknown_fields():
    a = shape2_one()
    msgs = [fill_message(PoseStamped(), p) for p in to_nav2(a)]
    assert [m.pose.position.x for m in msgs] == [1.0, 10.0, 20.0] and msgs[1].header.stamp.nanosec == 5
    g = fill_message(Goals(), to_nav2(a, distro="kilted"), item_types={"goals": PoseStamped})
    assert [m.pose.position.x for m in g.goals] == [1.0, 10.0, 20.0] and g.header.frame_id == "map"
    with pytest.raises(AttributeError, match="frame"):
        fill_message(PoseStamped(), {"header": {"frame": "map"}})


def building_answer() -> dict:
    """A real answer of the building demo: L1 -> lift -> L2 -> stairs -> L3 (make_building_answer.py)."""
    import json
    from pathlib import Path

    return json.loads((Path(__file__).parent / "data" / "building_answer.json").read_text())


def test_walker_on_the_building_demo_answer():
    a = building_answer()
    legs = list(to_nav2_legs(a))
    assert [lg.level_name for lg in legs] == ["L1", "L2", "L3"]
    assert [(lg.transition.type, lg.transition.from_level, lg.transition.to_level) for lg in legs[:2]] == \
        [("lift", "L1", "L2"), ("stairs", "L2", "L3")]
    for lg in legs:
        assert {p["pose"]["position"]["z"] for p in lg.poses} == {lg.elevation_m}
        assert all(p["header"]["frame_id"] == "map" for p in lg.poses)
    # Each leg ends at its transition's door and the next one starts near the other end of the ride.
    for lg, nxt in zip(legs, legs[1:]):
        t, end, first = lg.transition, lg.poses[-1]["pose"]["position"], nxt.poses[0]["pose"]["position"]
        assert math.dist((end["x"], end["y"]), (t.from_pose.x, t.from_pose.y)) < 0.5
        assert math.dist((first["x"], first["y"]), (t.to_pose.x, t.to_pose.y)) < 3.0
    assert legs[-1].poses[-1]["pose"] == a["goal"]["pose"]
    start = legs[0].poses[0]["pose"]["position"]
    assert math.dist((start["x"], start["y"]), (a["start"]["pose"]["position"]["x"],
                                                a["start"]["pose"]["position"]["y"])) < 3.0
    for distro in ("humble", "kilted"):
        msg = roundtrip(distro, NTP_GOAL, {"poses": to_nav2(a, leg=1, distro=distro), "behavior_tree": ""})
        assert len(msg.poses.goals if distro == "kilted" else msg.poses) == len(legs[1].poses)

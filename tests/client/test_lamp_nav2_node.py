"""lamp_nav2.node, the rclpy edge, wired to stand-ins of rclpy and its messages (ros_stubs): it
declares the parameters, queries in a worker thread and hands the answer back through the guard
condition, fills real-shaped goals (Humble list, Kilted nav_msgs/Goals) stamped by the node clock,
follows goal response, feedback and result, calls the Trigger hook between legs, cancels a
replaced goal, and answers ~/cancel. Not a substitute for colcon test on ROS 2 (test/test_launch.py):
it catches wiring mistakes in a module that cannot run here."""

from __future__ import annotations

import json
import time
import types
from pathlib import Path

import pytest

import ros_stubs
from lamp_client import Answer

ANSWER = json.loads((Path(__file__).parent / "data" / "building_answer.json").read_text())


@pytest.fixture(params=["humble", "kilted"])
def node(request, monkeypatch):
    stubs = ros_stubs.install(monkeypatch, kilted=request.param == "kilted")
    monkeypatch.setattr(ros_stubs.Node, "overrides", {"site_id": "sim-building", "level_name": "L1",
                                                      "transition_service": "/lift/ride"})
    from lamp_nav2.node import LampNav2Node

    n = LampNav2Node()
    n.logic.query = lambda text, start: Answer.model_validate(ANSWER)
    n.tf.transform = types.SimpleNamespace(
        header=types.SimpleNamespace(stamp=ros_stubs.Time(sec=1, nanosec=2)),
        transform=types.SimpleNamespace(translation=ros_stubs.Point(x=54.0, y=17.0),
                                        rotation=ros_stubs.Quaternion(z=0.7071068, w=0.7071068)))
    n.kilted, n.stubs = request.param == "kilted", stubs
    yield n
    n.close()


def spin(node, timeout=5.0):
    """The executor: wait for the worker thread's guard-condition trigger, then run its callback."""
    (guard,) = node.guards
    end = time.monotonic() + timeout
    while not guard.triggered and time.monotonic() < end:
        time.sleep(0.005)
    assert guard.triggered, "the query's outcome never came back"
    guard.triggered = 0
    guard.cb()


def states(node):
    return [json.loads(m.data)["state"] for m in node.pubs["~/state"].calls]


def sent_poses(goal, kilted):
    return goal.poses.goals if kilted else goal.poses


def test_node_drives_the_building_answer(node):
    assert set(node.param_values) >= {"lamp_url", "on_not_found", "transition_service"}
    assert node.logic.distro == ("kilted" if node.kilted else "humble")
    node.subs["~/goal"](ros_stubs.String(data="a tall wooden bookshelf"))
    spin(node)
    nav = node.nav
    for i, level in enumerate(["L1", "L2", "L3"]):
        goal, feedback, fut = nav.calls[i]
        poses = sent_poses(goal, node.kilted)
        assert all(isinstance(p, ros_stubs.PoseStamped) for p in poses)
        assert len(poses) == len(ANSWER["legs"][i]["nav_path"]["poses"])
        assert {(p.header.stamp.sec, p.header.stamp.nanosec) for p in poses} == {node.clock}
        assert {p.pose.position.z for p in poses} == {ANSWER["legs"][i]["elevation_m"]}
        handle = ros_stubs.GoalHandle(accepted=True)
        fut.set_result(handle)
        feedback(types.SimpleNamespace(feedback=types.SimpleNamespace(distance_remaining=2.5,
                                                                      number_of_poses_remaining=4)))
        handle.result_future.set_result(types.SimpleNamespace(status=4, result=types.SimpleNamespace()))
        if i < 2:
            ride = json.loads(node.pubs["~/transition"].calls[-1].data)
            assert (ride["from_level"], ride["to_level"]) == (level, f"L{i + 2}")
            req, hook = node.clients["/lift/ride"].calls[-1]
            hook.set_result(node.stubs.Trigger.Response(success=True, message="on the next level"))
    assert states(node)[-1] == "succeeded" and len(nav.calls) == 3
    assert json.loads(node.pubs["~/state"].calls[-1].data)["feedback"]["distance_remaining"] == 2.5


def test_node_cancels_a_replaced_goal_and_answers_cancel(node):
    node.subs["~/goal"](ros_stubs.String(data="a tall wooden bookshelf"))
    spin(node)
    _, _, fut = node.nav.calls[0]
    handle = ros_stubs.GoalHandle(accepted=True)
    fut.set_result(handle)
    node.subs["~/goal"](ros_stubs.String(data="somewhere else"))
    assert handle.canceled == 1
    handle.result_future.set_result(types.SimpleNamespace(status=5, result=types.SimpleNamespace()))
    spin(node)
    _, _, fut2 = node.nav.calls[1]
    node.subs["~/goal"](ros_stubs.String(data="a third"))  # replaced before Nav2 answered ...
    late = ros_stubs.GoalHandle(accepted=True)
    fut2.set_result(late)
    assert late.canceled == 1  # ... so the edge cancels it when it is accepted
    spin(node)
    resp = node.services["~/cancel"](node.stubs.Trigger.Request(), node.stubs.Trigger.Response())
    assert resp.success and states(node)[-1] == "canceled"
    resp = node.services["~/cancel"](node.stubs.Trigger.Request(), node.stubs.Trigger.Response())
    assert not resp.success and "nothing to cancel" in resp.message


def test_node_without_tf_or_nav2_fails_the_goal(node):
    node.tf.transform = None
    node.subs["~/goal"](ros_stubs.String(data="x"))
    assert states(node)[-1] == "failed" and not node.nav.calls
    node.tf.transform = types.SimpleNamespace(
        header=types.SimpleNamespace(stamp=ros_stubs.Time()),
        transform=types.SimpleNamespace(translation=ros_stubs.Point(), rotation=ros_stubs.Quaternion()))
    node.nav.ready = False
    node.subs["~/goal"](ros_stubs.String(data="x"))
    spin(node)
    assert states(node)[-1] == "failed" and "rejected" in json.loads(node.pubs["~/state"].calls[-1].data)["message"]

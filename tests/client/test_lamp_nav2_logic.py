"""ros2/lamp_nav2's decisions without ROS: lamp_nav2.logic.Navigator on the building demo's
three-leg answer (L1 -> lift -> L2 -> stairs -> L3), with a fake executor (the query in a real
worker thread, its outcome handed back to the test's thread as rclpy's guard condition does) and a
fake Nav2 action server. Goals are checked as real NavigateThroughPoses goals of the ROS 2 type
store (rosbags)."""

from __future__ import annotations

import copy
import json
import queue
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest

from lamp_client import Answer, LampApiError, LampClient, RetryPolicy
from lamp_nav2.logic import Navigator, make_query
from lamp_nav2.params import Params
from ros_shapes import NTP_GOAL, roundtrip

ANSWER = json.loads((Path(__file__).parent / "data" / "building_answer.json").read_text())
START = {"header": {"frame_id": "map", "stamp": {"sec": 0, "nanosec": 0}},
         "pose": ANSWER["start"]["pose"]}


class FakeRobot:
    """The Ports of lamp_nav2.logic: an executor thread (the test's), a worker thread for the
    query, a Nav2 action server that records goals, a transition hook and an operator channel."""

    def __init__(self):
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.pool = ThreadPoolExecutor(max_workers=1)
        self.query_threads, self.goals, self.canceled, self.hooks, self.asked, self.states = [], [], [], [], [], []
        self.clock, self.mono, self.logs = 100, 0.0, []

    # Ports
    def now(self):
        return {"sec": self.clock, "nanosec": 500}

    def monotonic(self):
        return self.mono

    def robot_start(self):
        return copy.deepcopy(START)

    def run_background(self, fn, done):
        def job():
            self.query_threads.append(threading.current_thread())
            try:
                res, err = fn(), None
            except BaseException as e:  # noqa: BLE001
                res, err = None, e
            self.inbox.put(lambda: done(res, err))
        self.pool.submit(job)

    def send_goal(self, token, poses):
        self.goals.append((token, poses))

    def cancel_goal(self, token):
        self.canceled.append(token)

    def call_transition(self, token, transition):
        self.hooks.append((token, transition))

    def ask_operator(self, request):
        self.asked.append(request)

    def publish_state(self, state):
        self.states.append(state["state"])

    def log(self, level, message):
        self.logs.append((level, message))

    # the executor
    def spin_once(self, timeout=10.0):
        self.inbox.get(timeout=timeout)()


def navigator(robot, answer=ANSWER, distro="humble", **params):
    p = Params.from_values({"site_id": "sim-building", "level_name": "L1", "transition_service": "/lift/ride",
                            **params})
    query = answer if callable(answer) else (lambda text, start: Answer.model_validate(answer))
    return Navigator(p, robot, query, distro=distro)


def started(text="a tall wooden bookshelf", **kw):
    """A navigator that was given ``text`` and has its answer (the executor ran the query's callback)."""
    robot = FakeRobot()
    nav = navigator(robot, **kw)
    nav.on_goal(text)
    robot.spin_once()
    return robot, nav


def drive_leg(nav, robot, i):
    token, poses = robot.goals[-1]
    assert token == (nav.gen, i) and nav.state == "driving"
    assert nav.on_goal_response(token, True)
    nav.on_feedback(token, {"distance_remaining": 3.0})
    robot.clock += 60  # a minute on the robot's clock
    nav.on_result(token, "succeeded")
    return poses


def test_legs_are_sent_in_order_with_the_hook_between_them():
    robot = FakeRobot()
    nav = navigator(robot)
    nav.on_goal("a tall wooden bookshelf")
    assert nav.state == "querying" and not robot.goals
    robot.spin_once()
    assert robot.query_threads and robot.query_threads[0] is not threading.current_thread()  # off the executor
    sent, stamps = [], []
    for i, (level, kind) in enumerate([("L1", "lift"), ("L2", "stairs"), ("L3", None)]):
        poses = drive_leg(nav, robot, i)
        leg = ANSWER["legs"][i]
        assert [p["pose"] for p in poses] == [p["pose"] for p in leg["nav_path"]["poses"]]
        (stamp,) = {p["header"]["stamp"]["sec"] for p in poses}  # one node-clock stamp per leg, taken when sent
        assert not stamps or stamp > stamps[-1]
        stamps.append(stamp)
        msg = roundtrip("humble", NTP_GOAL, {"poses": poses, "behavior_tree": ""})  # a real Nav2 goal
        assert len(msg.poses) == len(poses) and msg.poses[0].header.frame_id == "map"
        sent.append(level)
        if kind:
            assert nav.state == "transition"
            token, t = robot.hooks[-1]
            assert (t["type"], t["from_level"], t["to_level"]) == (kind, level, f"L{i + 2}")
            assert len(robot.goals) == i + 1  # nothing is sent before the hook says the ride is done
            nav.on_transition_done(token, True)
            assert nav.level == f"L{i + 2}"
    assert sent == ["L1", "L2", "L3"] and nav.state == "succeeded" and len(robot.hooks) == 2
    assert robot.states == ["querying", "driving", "transition", "driving", "transition", "driving", "succeeded"]
    assert not robot.canceled and not robot.asked


def test_stamps_come_from_the_node_clock():
    robot = FakeRobot()
    nav = navigator(robot)
    nav.on_goal("a tall wooden bookshelf")
    robot.clock = 4242  # e.g. simulated time (use_sim_time) when the answer comes
    robot.spin_once()
    (token, poses), = robot.goals
    assert {(p["header"]["stamp"]["sec"], p["header"]["stamp"]["nanosec"]) for p in poses} == {(robot.clock, 500)}
    assert ANSWER["legs"][0]["nav_path"]["header"]["stamp"]["sec"] != 4242  # not the server's wall clock


def test_kilted_goals_shape():
    robot, nav = started(distro="kilted")
    (_, poses), = robot.goals
    msg = roundtrip("kilted", NTP_GOAL, {"poses": poses, "behavior_tree": ""})
    assert msg.poses.header.frame_id == "map" and len(msg.poses.goals) == len(ANSWER["legs"][0]["nav_path"]["poses"])


def test_without_a_hook_the_operator_says_when_the_ride_is_done():
    robot, nav = started(transition_service="", transition_timeout_s=60.0)
    drive_leg(nav, robot, 0)
    assert nav.state == "transition" and not robot.hooks
    (req,) = robot.asked
    assert req["kind"] == "transition" and req["transition"]["id"] == "LIFT-1"
    nav.on_operator("done")
    assert nav.state == "driving" and robot.goals[-1][0] == (nav.gen, 1)
    drive_leg(nav, robot, 1)
    robot.mono += 61  # nobody answers this time: the timeout fails the goal
    nav.tick()
    assert nav.state == "failed" and "no answer within 60 s" in nav.message


def test_a_new_goal_cancels_the_one_in_progress():
    robot, nav = started()
    old, _ = robot.goals[0]
    assert nav.on_goal_response(old, True)
    nav.on_goal("somewhere else")
    assert robot.canceled == [old] and nav.state == "querying"
    nav.on_result(old, "canceled")  # the old goal's late result changes nothing
    assert nav.state == "querying"
    robot.spin_once()
    new, _ = robot.goals[-1]
    assert new == (old[0] + 1, 0) and nav.state == "driving"
    # A goal Nav2 accepts only after it was replaced is not wanted: the edge cancels it.
    nav.on_goal("a third goal")
    assert robot.canceled == [old, new]
    assert nav.on_goal_response(new, True) is False
    robot.spin_once()
    assert nav.state == "driving" and nav.on_cancel() and nav.state == "canceled" and len(robot.canceled) == 3


def test_found_false_aborts_by_default_and_asks_under_ask():
    lost = {**copy.deepcopy(ANSWER), "found": False, "confidence": 0.12}
    robot, nav = started("a unicorn", answer=lost)
    assert nav.state == "failed" and "probably not on this map" in nav.message and not robot.goals
    robot, nav = started("a unicorn", answer=lost, on_not_found="ask")
    assert nav.state == "confirming" and robot.asked[0]["kind"] == "not_found" and not robot.goals
    nav.on_operator("go")
    assert nav.state == "driving" and robot.goals[0][0] == (nav.gen, 0)


def test_failures_end_the_goal():
    robot, nav = started()
    token, _ = robot.goals[0]
    assert nav.on_goal_response(token, False) is False
    assert nav.state == "failed" and "rejected" in nav.message
    nav.on_goal("again")
    robot.spin_once()
    token, _ = robot.goals[-1]
    nav.on_goal_response(token, True)
    nav.on_result(token, "aborted", "no valid path")
    assert nav.state == "failed" and "no valid path" in nav.message
    nav.on_goal("again")
    robot.spin_once()
    drive_leg(nav, robot, 0)
    nav.on_transition_done(robot.hooks[-1][0], False, "the lift is out of order")
    assert nav.state == "failed" and "out of order" in nav.message

    def refuse(text, start):
        raise LampApiError(422, "START_OFF_MAP", "the start is 40 m from the driven graph")

    robot, nav = started("x", answer=refuse)
    assert nav.state == "failed" and "START_OFF_MAP" in nav.message and not robot.goals


def test_the_query_is_retried_after_a_503():
    seen = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(json.loads(request.content))
        if len(seen) == 1:
            return httpx.Response(503, headers={"Retry-After": "0"},
                                  json={"status": 503, "code": "NOT_READY", "detail": "maps are loading"})
        return httpx.Response(200, json=ANSWER)

    p = Params.from_values({"site_id": "sim-building", "level_name": "L1", "client_id": "amr-07"})
    with LampClient("http://lamp.test", transport=httpx.MockTransport(handler),
                    retry=RetryPolicy(attempts=3, wait_initial=0.01, jitter=0.01)) as lamp:
        robot = FakeRobot()
        nav = Navigator(p, robot, make_query(lamp, p))
        nav.on_goal("a tall wooden bookshelf")
        robot.spin_once()
    assert len(seen) == 2 and nav.state == "driving" and robot.goals[0][0] == (nav.gen, 0)
    body = seen[-1]
    assert body["start"]["level_name"] == "L1" and body["client_id"] == "amr-07"
    assert body["options"] == {"nav_path_spacing_m": 2.0}


def test_params_defaults_and_checks():
    p = Params.from_values({"allow_stairs": "true"})
    assert p.on_not_found == "abort" and p.allow_stairs is True and p.query_options()["allow_stairs"] is True
    with pytest.raises(ValueError, match="on_not_found"):
        Params.from_values({"on_not_found": "guess"})
    with pytest.raises(KeyError, match="unknown"):
        Params.from_values({"lamp": "x"})

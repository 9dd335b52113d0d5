"""The rclpy edge of lamp_nav2: topics, services, TF, the Nav2 action client and a worker thread
for the HTTP query. Every decision is :class:`lamp_nav2.logic.Navigator`'s (tested without ROS).

Interface (all names relative to the node, ``~/``):

- ``~/goal`` (sub, ``std_msgs/String``): a text goal; a new one cancels the goal in progress.
- ``~/cancel`` (service, ``std_srvs/Trigger``): cancel the goal in progress.
- ``~/state`` (pub, ``std_msgs/String``, JSON, transient local): state, leg, level, message.
- ``~/transition`` (pub, ``std_msgs/String``, JSON, transient local): the lift/stairs ride about to
  be taken (type, id, from/to level, door poses), published before the hook is called.
- ``~/operator_request`` (pub, ``std_msgs/String``, JSON) and ``~/operator`` (sub, ``std_msgs/String``):
  questions to an operator (``found: false`` under ``on_not_found: ask``; a transition when no
  ``transition_service`` is set) and the replies ``go``/``done``/``abort``.
- the ``transition_service`` (client, ``std_srvs/Trigger``): the lift/door hook; success = the robot
  is on the next level, at ``to_pose``.
- ``nav_action`` (client, ``nav2_msgs/action/NavigateThroughPoses``): one goal per leg.

ROS 2 is not installed where this project is developed: this module has not run there (see README).
"""

from __future__ import annotations

import json
import math
import queue
import time
from concurrent.futures import ThreadPoolExecutor

import rclpy
from action_msgs.msg import GoalStatus
from geometry_msgs.msg import PoseStamped
from nav2_msgs.action import NavigateThroughPoses
from rclpy.action import ActionClient
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile
from rclpy.time import Time
from std_msgs.msg import String
from std_srvs.srv import Trigger
from tf2_ros import Buffer, TransformListener

from lamp_client import LampClient, fill_message, pose_stamped_start

from .logic import Navigator, make_query, state_json
from .params import DEFAULTS, Params

RESULT = {GoalStatus.STATUS_SUCCEEDED: "succeeded", GoalStatus.STATUS_ABORTED: "aborted",
          GoalStatus.STATUS_CANCELED: "canceled"}


def goal_shape() -> str:
    """``kilted`` when this distribution's NavigateThroughPoses.Goal.poses is a nav_msgs/Goals."""
    return "kilted" if hasattr(NavigateThroughPoses.Goal().poses, "goals") else "humble"


class LampNav2Node(Node):
    def __init__(self) -> None:
        super().__init__("lamp_nav2")
        for name, default in DEFAULTS.items():
            self.declare_parameter(name, default)
        self.cfg = Params.from_values({n: self.get_parameter(n).value for n in DEFAULTS})
        p = self.cfg
        self.lamp = LampClient(p.lamp_url, timeout=p.query_timeout_s, retry_total_s=p.retry_total_s,
                               api_key=p.api_key or None)
        self.worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lamp-query")
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.wake = self.create_guard_condition(self._drain)
        self.tf = Buffer()
        self.tf_listener = TransformListener(self.tf, self)
        self.nav = ActionClient(self, NavigateThroughPoses, p.nav_action)
        self.goal_handles: dict = {}
        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.state_pub = self.create_publisher(String, "~/state", latched)
        self.transition_pub = self.create_publisher(String, "~/transition", latched)
        self.operator_pub = self.create_publisher(String, "~/operator_request", 10)
        self.hook = self.create_client(Trigger, p.transition_service) if p.transition_service else None
        distro = goal_shape() if p.ros_distro == "auto" else p.ros_distro
        self.logic = Navigator(p, self, make_query(self.lamp, p), distro=distro)
        self.create_subscription(String, "~/goal", lambda m: self.logic.on_goal(m.data), 10)
        self.create_subscription(String, "~/operator", lambda m: self.logic.on_operator(m.data), 10)
        if p.level_topic:
            self.create_subscription(String, p.level_topic, lambda m: self.logic.on_level(m.data), 10)
        self.create_service(Trigger, "~/cancel", self._cancel)
        self.create_timer(0.5, self.logic.tick)
        self.publish_state(self.logic.snapshot())

    # ------------------------------------------------------------------ Ports
    def now(self) -> dict:
        sec, nanosec = self.get_clock().now().seconds_nanoseconds()
        return {"sec": int(sec), "nanosec": int(nanosec)}

    def monotonic(self) -> float:
        return time.monotonic()

    def robot_start(self) -> dict:
        t = self.tf.lookup_transform(self.cfg.map_frame, self.cfg.base_frame, Time())
        q, tr = t.transform.rotation, t.transform.translation
        yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
        st = t.header.stamp
        return pose_stamped_start(tr.x, tr.y, yaw, z=tr.z, sec=st.sec, nanosec=st.nanosec)

    def run_background(self, fn, done) -> None:
        def job():
            try:
                res, err = fn(), None
            except BaseException as e:  # noqa: BLE001 - handed to the logic
                res, err = None, e
            self.inbox.put(lambda: done(res, err))
            self.wake.trigger()
        self.worker.submit(job)

    def _drain(self) -> None:  # on the executor thread
        while True:
            try:
                self.inbox.get_nowait()()
            except queue.Empty:
                return

    def send_goal(self, token, poses) -> None:
        if not self.nav.server_is_ready():
            self.logic.on_goal_response(token, False)
            return
        goal = NavigateThroughPoses.Goal()
        if isinstance(poses, dict):  # nav_msgs/Goals (Kilted and later)
            fill_message(goal.poses, poses, item_types={"goals": PoseStamped})
        else:
            goal.poses = [fill_message(PoseStamped(), p) for p in poses]
        fut = self.nav.send_goal_async(goal, feedback_callback=lambda fb: self.logic.on_feedback(
            token, {"distance_remaining": float(fb.feedback.distance_remaining),
                    "number_of_poses_remaining": int(fb.feedback.number_of_poses_remaining)}))
        fut.add_done_callback(lambda f: self._goal_response(token, f.result()))

    def _goal_response(self, token, handle) -> None:
        if not handle.accepted:
            self.logic.on_goal_response(token, False)
            return
        if not self.logic.on_goal_response(token, True):  # replaced while Nav2 was answering
            handle.cancel_goal_async()
            return
        self.goal_handles[token] = handle
        handle.get_result_async().add_done_callback(lambda f: self._result(token, f.result()))

    def _result(self, token, res) -> None:
        self.goal_handles.pop(token, None)
        err = getattr(res.result, "error_msg", "") or ""
        self.logic.on_result(token, RESULT.get(res.status, f"status {res.status}"), err)

    def cancel_goal(self, token) -> None:
        handle = self.goal_handles.pop(token, None)
        if handle is not None:
            handle.cancel_goal_async()

    def call_transition(self, token, transition) -> None:
        self.transition_pub.publish(String(data=json.dumps(transition)))
        if not self.hook.service_is_ready():
            self.logic.on_transition_done(token, False, f"{self.cfg.transition_service} is not available")
            return
        fut = self.hook.call_async(Trigger.Request())
        fut.add_done_callback(lambda f: self.logic.on_transition_done(token, f.result().success, f.result().message))

    def ask_operator(self, request) -> None:
        if request.get("kind") == "transition":
            self.transition_pub.publish(String(data=json.dumps(request["transition"])))
        self.operator_pub.publish(String(data=json.dumps(request)))

    def publish_state(self, state) -> None:
        self.state_pub.publish(String(data=state_json(state)))

    def log(self, level: str, message: str) -> None:
        {"error": self.get_logger().error, "warn": self.get_logger().warning}.get(level, self.get_logger().info)(
            message)

    # ------------------------------------------------------------------ services
    def _cancel(self, _req, resp):
        resp.success = self.logic.on_cancel()
        resp.message = "canceled" if resp.success else f"nothing to cancel ({self.logic.state})"
        return resp

    def close(self) -> None:
        self.worker.shutdown(wait=False, cancel_futures=True)
        self.lamp.close()


def main(args=None) -> None:
    rclpy.init(args=args)
    node = LampNav2Node()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.close()
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()

"""A ROS 2 node: language goals on ``/lamp/goal`` (``std_msgs/String``) become Nav2
``NavigateThroughPoses`` goals along the route the LAMP service answers.

    ros2 run ... or: python3 lamp_nav2_goal.py --ros-args -p lamp_url:=http://lamp:8000 -p site_id:=hq

The robot's start is its current pose in ``map`` (from TF ``map -> base_link``), sent as a
``geometry_msgs/PoseStamped``. The poses come from ``lamp_client.to_nav2`` and are copied into
messages with ``lamp_client.fill_message`` (both tested without ROS in the project's suite).
ROS 2 is not installed where this project is developed and tested: this node itself has
never run there.
"""

from __future__ import annotations

import math

import rclpy
from geometry_msgs.msg import PoseStamped
from nav2_msgs.action import NavigateThroughPoses
from rclpy.action import ActionClient
from rclpy.node import Node
from std_msgs.msg import String
from tf2_ros import Buffer, TransformListener

from lamp_client import LampApiError, LampClient, fill_message, pose_stamped_start, to_nav2


class LampGoalNode(Node):
    def __init__(self) -> None:
        super().__init__("lamp_goal")
        self.declare_parameter("lamp_url", "http://127.0.0.1:8000")
        self.declare_parameter("site_id", "sim-small")
        self.declare_parameter("level_name", "")
        self.declare_parameter("client_id", "")
        p = self.get_parameter
        self.lamp = LampClient(p("lamp_url").value, timeout=10.0, retries=3)
        self.site_id = p("site_id").value
        self.level = p("level_name").value or None
        self.client_id = p("client_id").value or None
        self.tf = Buffer()
        self.tf_listener = TransformListener(self.tf, self)
        self.nav = ActionClient(self, NavigateThroughPoses, "navigate_through_poses")
        self.create_subscription(String, "/lamp/goal", self.on_goal, 10)

    def robot_start(self) -> dict:
        t = self.tf.lookup_transform("map", "base_link", rclpy.time.Time())
        q = t.transform.rotation
        yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
        tr = t.transform.translation
        return pose_stamped_start(tr.x, tr.y, yaw, z=tr.z, level_name=self.level,
                                  sec=t.header.stamp.sec, nanosec=t.header.stamp.nanosec)

    def on_goal(self, msg: String) -> None:
        try:
            answer = self.lamp.query(self.site_id, text=msg.data, start=self.robot_start(), client_id=self.client_id)
        except LampApiError as e:  # e.g. START_OFF_MAP, UNKNOWN_LEVEL: say why, do not move
            self.get_logger().error(f"LAMP refused '{msg.data}': {e.code}: {e.detail}")
            return
        except Exception as e:  # noqa: BLE001 - no TF yet, service unreachable, ...
            self.get_logger().error(f"no route for '{msg.data}': {e}")
            return
        if not answer.found:
            self.get_logger().warn(f"'{msg.data}' is probably not on this map (confidence {answer.confidence})")
            return
        goal = NavigateThroughPoses.Goal()
        goal.poses = [fill_message(PoseStamped(), p) for p in to_nav2(answer)]
        self.get_logger().info(f"'{msg.data}': {len(goal.poses)} via-points, goal score {answer.goal.score:.3f}")
        self.nav.wait_for_server()
        self.nav.send_goal_async(goal)


def main() -> None:
    rclpy.init()
    node = LampGoalNode()
    try:
        rclpy.spin(node)
    finally:
        node.lamp.close()
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":
    main()

"""colcon test: the node under launch_testing, on a ROS 2 machine (not run where LAMP is developed:
no ROS 2 there). It starts lamp_nav2 with a static TF map -> base_link and a LAMP URL nothing
listens on, and checks that the node publishes its state, takes a goal on ~/goal without
blocking its executor, and ends it as failed once the query's bounded retries give up.

    colcon build --packages-select lamp_nav2 && colcon test --packages-select lamp_nav2 \
        && colcon test-result --verbose
"""

import json
import time
import unittest

import launch
import launch_ros.actions
import launch_testing.actions
import launch_testing.asserts
import pytest
import rclpy
from rclpy.qos import DurabilityPolicy, QoSProfile
from std_msgs.msg import String
from std_srvs.srv import Trigger


@pytest.mark.launch_test
def generate_test_description():
    tf = launch_ros.actions.Node(package="tf2_ros", executable="static_transform_publisher",
                                 arguments=["--frame-id", "map", "--child-frame-id", "base_link", "--x", "1.0"])
    node = launch_ros.actions.Node(
        package="lamp_nav2", executable="lamp_nav2", name="lamp_nav2", output="screen",
        parameters=[{"lamp_url": "http://127.0.0.1:9", "site_id": "sim-small", "level_name": "L1",
                     "query_timeout_s": 0.5, "retry_total_s": 2.0}])
    return launch.LaunchDescription([tf, node, launch_testing.actions.ReadyToTest()]), {"lamp": node}


class TestLampNav2(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        rclpy.init()
        cls.node = rclpy.create_node("lamp_nav2_test")
        cls.states = []
        latched = QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        cls.node.create_subscription(String, "/lamp_nav2/state", lambda m: cls.states.append(json.loads(m.data)),
                                     latched)
        cls.goal = cls.node.create_publisher(String, "/lamp_nav2/goal", 10)
        cls.cancel = cls.node.create_client(Trigger, "/lamp_nav2/cancel")

    @classmethod
    def tearDownClass(cls):
        cls.node.destroy_node()
        rclpy.shutdown()

    def spin_until(self, cond, timeout=30.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end and not cond():
            rclpy.spin_once(self.node, timeout_sec=0.1)
        return cond()

    def test_goal_fails_cleanly_without_a_service(self):
        self.assertTrue(self.spin_until(lambda: any(s["state"] == "idle" for s in self.states)))
        self.assertTrue(self.spin_until(lambda: self.goal.get_subscription_count() > 0))
        self.goal.publish(String(data="a bench"))
        self.assertTrue(self.spin_until(lambda: any(s["state"] == "querying" for s in self.states)))
        # The executor is free while the query retries: the cancel service answers at once.
        self.assertTrue(self.cancel.wait_for_service(timeout_sec=5.0))
        fut = self.cancel.call_async(Trigger.Request())
        self.assertTrue(self.spin_until(fut.done, timeout=2.0))
        self.assertTrue(fut.result().success)
        self.goal.publish(String(data="a bench"))
        self.assertTrue(self.spin_until(lambda: self.states[-1]["state"] == "failed", timeout=30.0))
        self.assertIn("no answer", self.states[-1]["message"])


@launch_testing.post_shutdown_test()
class TestShutdown(unittest.TestCase):
    def test_exit_code(self, proc_info):
        launch_testing.asserts.assertExitCodes(proc_info, allowable_exit_codes=[0, -2, -15])

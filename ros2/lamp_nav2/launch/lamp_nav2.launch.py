"""ros2 launch lamp_nav2 lamp_nav2.launch.py lamp_url:=http://lamp:8000 site_id:=building level_name:=L1

Starts the lamp_nav2 node with config/params.yaml (or params_file:=...); the string arguments in
OVERRIDES, when given, override the file's values.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

OVERRIDES = ("lamp_url", "site_id", "level_name", "client_id", "transition_service")


def _node(context):
    over = {n: LaunchConfiguration(n).perform(context) for n in OVERRIDES}
    over = {n: v for n, v in over.items() if v != ""}
    sim = LaunchConfiguration("use_sim_time").perform(context).lower() in ("1", "true")
    return [Node(package="lamp_nav2", executable="lamp_nav2", name="lamp_nav2",
                 namespace=LaunchConfiguration("namespace"), output="screen",
                 parameters=[LaunchConfiguration("params_file").perform(context), {"use_sim_time": sim, **over}])]


def generate_launch_description():
    share = get_package_share_directory("lamp_nav2")
    args = [DeclareLaunchArgument("params_file", default_value=os.path.join(share, "config", "params.yaml"),
                                  description="parameters of the node"),
            DeclareLaunchArgument("use_sim_time", default_value="false"),
            DeclareLaunchArgument("namespace", default_value="")]
    args += [DeclareLaunchArgument(n, default_value="", description=f"overrides {n} of params_file")
             for n in OVERRIDES]
    return LaunchDescription([*args, OpaqueFunction(function=_node)])

<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>lamp_nav2</name>
  <version>0.2.0</version>
  <description>Language goals to Nav2, floor by floor: asks a LAMP service for a route and drives it with NavigateThroughPoses, one goal per level, calling a lift/stairs hook between levels.</description>
  <maintainer email="lamp@example.com">LAMP maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>action_msgs</exec_depend>
  <exec_depend>nav2_msgs</exec_depend>
  <exec_depend>tf2_ros</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-httpx</exec_depend>
  <exec_depend>python3-pydantic</exec_depend>
  <!-- lamp-client (and its stamina) have no rosdep key: pip install ./lamp_client (README). -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>launch_testing</test_depend>
  <test_depend>launch_testing_ros</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>

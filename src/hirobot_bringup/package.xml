<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hirobot_bringup</name>
  <version>0.1.0</version>
  <description>Starts and operates the hirobot graph: launcher, parameter YAML, Fast DDS profile, the hirobot CLI, bag recorder/player nodes and the console transcript node.</description>
  <maintainer email="dev@hirobot.invalid">hirobot developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>hirobot_common</exec_depend>
  <exec_depend>hirobot_msgs</exec_depend>
  <exec_depend>hirobot_sim</exec_depend>
  <exec_depend>hirobot_low</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-psutil</exec_depend>
  <!-- only on a full ROS 2 install, for launch/hirobot.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>

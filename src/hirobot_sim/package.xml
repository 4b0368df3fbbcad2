<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hirobot_sim</name>
  <version>0.1.0</version>
  <description>MuJoCo worlds of the three Hi Robot domains, the scripted expert, task scoring, and the robot bridge node.</description>
  <maintainer email="dev@hirobot.invalid">hirobot developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>hirobot_common</exec_depend>
  <exec_depend>hirobot_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <!-- mujoco (PyPI mujoco==4.0.1) has no rosdep key: scripts/setup installs it -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>

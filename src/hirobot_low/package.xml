<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hirobot_low</name>
  <version>0.1.0</version>
  <description>Low-level policy of Hi Robot: a pi0-style flow-matching VLA that turns images, a command and the joint state into action chunks.</description>
  <maintainer email="dev@hirobot.invalid">hirobot developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>hirobot_common</exec_depend>
  <exec_depend>hirobot_msgs</exec_depend>
  <!-- torch (PyPI torch==2.13.0 CPU) has no rosdep key: scripts/setup installs it -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>

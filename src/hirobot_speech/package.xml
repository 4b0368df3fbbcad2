<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hirobot_speech</name>
  <version>0.1.0</version>
  <description>Speech for hirobot: offline speech-to-text for interjections and text-to-speech for the robot's utterances.</description>
  <maintainer email="dev@hirobot.invalid">hirobot developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>hirobot_common</exec_depend>
  <exec_depend>hirobot_msgs</exec_depend>
  <exec_depend>hirobot_high</exec_depend>
  <exec_depend>hirobot_sim</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>espeak-ng</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>

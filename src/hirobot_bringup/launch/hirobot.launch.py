"""``ros2 launch hirobot_bringup hirobot.launch.py`` on a full ROS 2 Jazzy install.

Starts the same graph as ``hirobot launch``: the nodes of config/graph.yaml with config/params.yaml.
Arguments: graph:=<graph yaml> params:=<parameter yaml> (defaults: the installed ones).
"""

import os

import yaml
from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

CONFIG = os.path.join(get_package_share_directory("hirobot_bringup"), "config")


def nodes_from_graph(context):
    graph_file = LaunchConfiguration("graph").perform(context)
    with open(graph_file) as f:
        graph = yaml.safe_load(f)
    params = LaunchConfiguration("params").perform(context) or os.path.join(
        os.path.dirname(graph_file), graph.get("parameters", "params.yaml"))
    actions = []
    for spec in graph["nodes"]:
        if not spec.get("enabled", True):
            continue
        actions.append(Node(
            package=spec["package"], executable=spec["executable"], name=spec["name"], output="screen",
            arguments=[str(a) for a in spec.get("arguments", [])],
            parameters=[params, spec.get("parameters", {})],
            respawn=spec.get("respawn", False), respawn_delay=spec.get("respawn_delay", 1.0),
            on_exit=Shutdown() if spec.get("required", False) else None,
        ))
    return actions


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("graph", default_value=os.path.join(CONFIG, "graph.yaml")),
        DeclareLaunchArgument("params", default_value=""),
        OpaqueFunction(function=nodes_from_graph),
    ])

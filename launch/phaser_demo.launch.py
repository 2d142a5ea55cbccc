"""Launch the phaser_ros closed loop: actuator, controller, monitor, setpoint.

For a ROS 2 Jazzy install (``launch`` and ``launch_ros`` are not available as
wheels, so this file cannot run in the pip venv)::

    ros2 launch phaser_ros phaser_demo.launch.py
    ros2 launch phaser_ros phaser_demo.launch.py preset:=sma mode:=variable kind:=fig18

Each node reads ``config/<preset>.yaml`` from the package's share folder
(written by ``tools/make_configs.py`` from the core's design procedure).
``mode`` (controller) and ``kind`` (setpoint) override the file only when
given; left out, the file's values stand (phaser_ros.launch_args).
"""

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch_ros.actions import Node

from phaser_ros.launch_args import NODES, OVERRIDES, node_parameters


def _nodes(context):
    configs = context.launch_configurations
    given = {name: configs.get(name, "") for name in OVERRIDES}
    params = node_parameters(get_package_share_directory("phaser_ros"), configs["preset"], given)
    return [Node(package="phaser_ros", executable=node, name=node, output="screen",
                 parameters=params[node]) for node in NODES]


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("preset", default_value="piezo",
                              description="parameter file config/<preset>.yaml: piezo or sma"),
        DeclareLaunchArgument("mode", default_value="",
                              description="controller phaser mode (variable, fixed, hilbert, pd, "
                                          "gain_only); default: the preset file's"),
        DeclareLaunchArgument("kind", default_value="",
                              description="setpoint signal (sine, triangle, steps, fig18, "
                                          "fig18_continuous, sweep, stepped_sine); default: the "
                                          "preset file's"),
        OpaqueFunction(function=_nodes),
    ])

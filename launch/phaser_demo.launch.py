"""Launch the phaser_ros closed loop: actuator, controller, monitor, setpoint.

For a ROS 2 Jazzy install (``launch`` and ``launch_ros`` are not available as
wheels, so this file cannot run in the pip venv)::

    ros2 launch phaser_ros phaser_demo.launch.py
    ros2 launch phaser_ros phaser_demo.launch.py preset:=sma mode:=fixed kind:=fig18

Each node reads ``config/<preset>.yaml`` (written by ``tools/make_configs.py``
from the core's design procedure); ``mode`` and ``kind`` override the
controller's phaser mode and the setpoint signal.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    share = get_package_share_directory("phaser_ros")
    preset = LaunchConfiguration("preset")
    # a list of substitutions is concatenated: <share>/config/<preset>.yaml
    params_file = [os.path.join(share, "config", ""), preset, ".yaml"]
    mode = LaunchConfiguration("mode")
    kind = LaunchConfiguration("kind")
    return LaunchDescription([
        DeclareLaunchArgument("preset", default_value="piezo",
                              description="transducer preset: piezo or sma"),
        DeclareLaunchArgument("mode", default_value="variable",
                              description="variable, fixed, hilbert, pd or gain_only"),
        DeclareLaunchArgument("kind", default_value="sine",
                              description="setpoint signal: sine, triangle, steps, fig18, "
                                          "fig18_continuous, sweep, stepped_sine"),
        Node(package="phaser_ros", executable="actuator", name="actuator", output="screen",
             parameters=[params_file]),
        Node(package="phaser_ros", executable="controller", name="controller",
             output="screen", parameters=[params_file, {"mode": mode}]),
        Node(package="phaser_ros", executable="monitor", name="monitor", output="screen",
             parameters=[params_file]),
        Node(package="phaser_ros", executable="setpoint", name="setpoint", output="screen",
             parameters=[params_file, {"kind": kind}]),
    ])

"""The phaser_ros ROS 2 nodes: actuator, controller, monitor, setpoint, and the
multi-channel multi_actuator, multi_controller and multi_monitor.

Each module has ``main(args=None)`` (``ros2 run phaser_ros <name>``, or
``python -m phaser_ros.nodes.<name>``); the nodes are thin adapters over
:mod:`phaser_ros.core`.
"""

__all__ = ["actuator", "controller", "monitor", "setpoint", "multi_actuator", "multi_controller",
           "multi_monitor"]

"""phaser_ros: phase-control hysteresis reduction for smart-material actuators on ROS 2.

The numerical core lives in :mod:`phaser_ros.core` (numpy/scipy only, never
rclpy); the ROS 2 nodes in :mod:`phaser_ros.nodes` are thin adapters over it.
"""

__version__ = "0.1.0"

"""rosbag2 tools: read/write bags, record the graph, replay, analyse offline.

Modules
-------
io        reading any rosbag2 bag (directory with ``metadata.yaml``, or a
          single ``.mcap`` / ``.db3`` file, optionally zstd-compressed) and
          writing version-9 bags (MCAP or sqlite3); no rclpy.
record    :class:`~phaser_ros.bag.record.BagRecorder` and ``phaser-ros record``.
play      :class:`~phaser_ros.bag.play.Player` and ``phaser-ros play``.
analyze   offline loop measures L and M (``phaser-ros analyze``); no rclpy.

Nothing is imported here: import the module you need.  ``io`` and
``analyze`` need no ROS (numpy, rosbags, zstandard); ``record`` and ``play``
import rclpy when they run.
"""

__all__: list[str] = []

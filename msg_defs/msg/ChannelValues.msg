# One sample of every channel of a multi-channel node (multi_actuator, multi_controller):
# the commands (command, command_applied), the displacements (displacement) or the
# setpoints (setpoint_stamped) of all channels at one instant.
# values: one per channel, in the order of the node's `channels` parameter (the
#   publisher's and the subscriber's lists must be the same); a message whose length
#   is not the number of channels is refused and counted, never truncated. Units as
#   in StampedScalar: the actuator driver's own units, which phaser_ros does not
#   convert (simulated transducer: normalised "input units" for commands, "output
#   units" for displacements and setpoints); SI is not implied.
# header.stamp: when the samples were taken (displacement), sent (command,
#   command_applied: the displacement's stamp) or when they apply (setpoint_stamped),
#   on the host's system clock (see the README, "Time stamps"); one stamp for all
#   channels.
std_msgs/Header header
float64[] values

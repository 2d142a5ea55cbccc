# One sample of a scalar signal: the actuator's command (command, command_applied)
# or its displacement (displacement).
# value: in the actuator driver's units, which phaser_ros does not convert: with
#   the simulated transducer these are its normalised units (command: "input
#   units", e.g. the piezo's normalised drive voltage, limit +/-5; displacement:
#   "output units"); with a real driver, whatever it reads and writes (volts,
#   amperes, metres, ...). SI is not implied.
# header.stamp: when the sample was taken (displacement) or sent (command), on the
#   host's system clock (see the README, "Time stamps").
std_msgs/Header header
float64 value

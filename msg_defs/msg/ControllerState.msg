# State of the phase-control loop at one control cycle.
# The first fields mirror control_msgs/SingleDOFState.
# Units: "output units" = the displacement's, "input units" = the command's (see
# StampedScalar); times in microseconds. header.stamp: the instant the cycle's
# command was sent, on the host's system clock (the command carries the same stamp).
std_msgs/Header header

float64 reference          # setpoint r in force this cycle (output units)
float64 feedback           # measured displacement y used this cycle (output units)
float64 error              # r - y (output units)
float64 output             # command u sent to the actuator, after saturation (input units)

float64 phaser_angle_deg   # current phaser lead angle, degrees (positive = lead)
float64 magnitude          # magnitude estimate selecting the angle (units of magnitude_source's signal)
bool saturated             # true if the command was limited to [command_min, command_max] this cycle
bool enabled               # false while the loop is open (disabled, or reference timed out): command held
string mode                # the mode parameter in force, one of 'variable', 'fixed', 'hilbert',
                           # 'pd', 'gain_only', 'feedforward_fixed', 'feedforward_variable',
                           # 'inverse_preisach', 'inverse_preisach_fixed' or
                           # 'inverse_preisach_variable'

uint64 cycle               # control cycle counter since start
float64 cycle_period_us    # measured period of this cycle (start to start), microseconds
float64 compute_time_us    # compute time of the PREVIOUS cycle, microseconds: this message is
                           # published while this cycle is still running, before its own
                           # compute time is known (NaN in the first cycle)
float64 period_error_us    # cycle_period_us minus the nominal period, microseconds
uint64 overruns            # cycles that missed their deadline since start
float64 latency_us         # age of the feedback sample when used: command stamp minus the
                           # displacement's stamp, microseconds (NaN while the feedback is stale)
uint32 rejected_setpoints  # setpoints refused since start or ~/reset: NaN/inf, or outside
                           # [setpoint_min, setpoint_max] (never clamped; the last good one is kept)

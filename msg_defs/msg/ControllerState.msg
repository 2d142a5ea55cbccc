# State of the phase-control loop at one control cycle.
# The first fields mirror control_msgs/SingleDOFState.
std_msgs/Header header

float64 reference          # setpoint r (units of the displacement)
float64 feedback           # measured displacement y
float64 error              # r - y
float64 output             # command u sent to the actuator (after saturation)

float64 phaser_angle_deg   # current phaser lead angle, degrees (positive = lead)
float64 magnitude          # magnitude estimate selecting the angle (units of its signal)
bool saturated             # true if the command hit command_limits this cycle
bool enabled               # false while the loop is disabled (command held)
string mode                # 'variable', 'fixed', 'hilbert', 'pd' or 'gain_only'

uint64 cycle               # control cycle counter since start
float64 cycle_period_us    # measured period of this cycle, microseconds
float64 compute_time_us    # time spent computing this cycle, microseconds
float64 period_error_us    # cycle_period_us minus nominal period, microseconds
uint64 overruns            # cycles that missed their deadline since start
float64 latency_us         # feedback sample age when used, microseconds
uint32 rejected_setpoints  # setpoints rejected (NaN/inf) since start

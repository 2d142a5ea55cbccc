# Hysteresis measures of one closed input/output loop (max -> min -> max of
# the input), Cruz-Hernandez & Hayward 2001, Sec. VII.
std_msgs/Header header

uint32 loop_index                   # index of the loop since start
float64 arc_length                  # L: polygonal length of the (input, output) loop
float64 average_measure             # M: mean distance between ascending and descending paths
float64 average_measure_normalized  # M / output peak-to-peak (dimensionless)
float64 amplitude                   # half the input peak-to-peak over the loop
float64 output_peak_to_peak         # output peak-to-peak over the loop
float64 period_s                    # loop duration, seconds
float64 lag_deg                     # first-harmonic phase lag of output vs input, degrees
string input_topic                  # topic of the input signal
string output_topic                 # topic of the output signal

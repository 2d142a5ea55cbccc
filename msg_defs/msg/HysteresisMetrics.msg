# Hysteresis measures of one closed input/output loop (max -> min -> max of
# the input), Cruz-Hernandez & Hayward 2001, Sec. VII.
# Units: "input units" and "output units" are those of the monitored signals
# (input_topic, output_topic; default: the controller's reference and feedback,
# both in the displacement's units). header.stamp: the stamp of the sample at
# which the loop was found closed (the inputs' time base: live, the host clock;
# replayed from a bag, the recorded stamps).
std_msgs/Header header

uint32 loop_index                   # index of the loop since start or ~/reset
float64 arc_length                  # L: length of the polygonal (input, output) loop, sqrt(dx^2 + dy^2)
                                    #   summed over samples: input and output units combined (one unit
                                    #   when both are the same, as by default)
float64 average_measure             # M: mean distance between ascending and descending paths, same
                                    #   units as arc_length
float64 average_measure_normalized  # M / output_peak_to_peak (dimensionless)
float64 amplitude                   # half the input peak-to-peak over the loop (input units)
float64 output_peak_to_peak         # output peak-to-peak over the loop (output units)
float64 period_s                    # loop duration, seconds
float64 lag_deg                     # first-harmonic phase lag of output vs input, degrees (positive = output lags)
string input_topic                  # topic of the input signal
string output_topic                 # topic of the output signal

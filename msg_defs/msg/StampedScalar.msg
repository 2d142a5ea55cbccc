# One sample of a scalar signal (actuator displacement or command), SI units
# of the signal; header.stamp is the sample time.
std_msgs/Header header
float64 value

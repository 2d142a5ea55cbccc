cmake_minimum_required(VERSION 3.8)
project(msg_defs)

# Interface package for phaser_ros: stamped scalars, controller state,
# online hysteresis metrics, per-channel values and the channel switch service.  Built with rosidl from the ROS 2 Jazzy wheels
# (see tools/build_msg_defs.sh) or with colcon on a regular ROS install.

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/StampedScalar.msg"
  "msg/ControllerState.msg"
  "msg/HysteresisMetrics.msg"
  "msg/ChannelValues.msg"
  "srv/SwitchChannels.srv"
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()

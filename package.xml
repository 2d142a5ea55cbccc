<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>phaser_ros</name>
  <version>0.1.0</version>
  <description>Hysteresis compensation by phase control (Cruz-Hernandez and Hayward, IEEE TCST 2001): variable-phaser lead controller, simulated Preisach transducer, setpoint generator and online hysteresis measures (arc length L, average measure M) as ROS 2 nodes.</description>
  <maintainer email="phaser_ros@example.com">phaser_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every package the Python code and the launch file import
       (checked by tests/test_manifest.py against an import scan). -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>msg_defs</exec_depend>
  <!-- managed nodes (rclpy.lifecycle) and the launch file's transitions -->
  <exec_depend>lifecycle_msgs</exec_depend>
  <!-- launch/phaser_demo.launch.py, run by `ros2 launch` (ros2launch) -->
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ros2launch</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- bags without rosbag2: rosbags (pip), zstd-compressed bags, metadata.yaml as rosbag2 writes it -->
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-zstandard</exec_depend>
  <exec_depend>python3-ruamel.yaml</exec_depend>
  <!-- the visa actuator driver: PyVISA on its pure-Python backend (serial through pyserial) -->
  <exec_depend>python3-pyvisa</exec_depend>
  <exec_depend>python3-pyvisa-py</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>

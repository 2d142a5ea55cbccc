<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of the phaser_ros nodes for ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET,
  which is also what an unset range means in ROS 2 Jazzy (and for SYSTEM_DEFAULT):
  Fast DDS's default discovery (multicast on the subnet), UDPv4 only, no shared
  memory; see fastdds_localhost.xml beside this file for why.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
    <transport_descriptors>
        <transport_descriptor>
            <transport_id>phaser_ros_udpv4</transport_id>
            <type>UDPv4</type>
            <non_blocking_send>true</non_blocking_send>
        </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="phaser_ros_subnet" is_default_profile="true">
        <rtps>
            <userTransports>
                <transport_id>phaser_ros_udpv4</transport_id>
            </userTransports>
            <useBuiltinTransports>false</useBuiltinTransports>
        </rtps>
    </participant>
</profiles>

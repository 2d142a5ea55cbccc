<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of the phaser_ros nodes for ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
  together with ROS_STATIC_PEERS (Fast DDS 2.14, ROS 2 Jazzy): UDPv4 only, no shared
  memory (see fastdds_localhost.xml beside this file for why).

  Discovery as rmw_fastrtps does it for LOCALHOST with static peers: no multicast (a
  unicast metatraffic locator on every interface keeps Fast DDS from creating the
  default multicast one), 127.0.0.1 as initial peer; rmw adds the ROS_STATIC_PEERS
  addresses as initial peers (phaser_ros.ros.runtime.configure_middleware hands rmw
  SUBNET with this profile, as with fastdds_localhost.xml). Unlike that profile, the
  UDP transport is not restricted to the loopback interface: the static peers are on
  other hosts.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
    <transport_descriptors>
        <transport_descriptor>
            <transport_id>phaser_ros_udpv4</transport_id>
            <type>UDPv4</type>
            <maxInitialPeersRange>32</maxInitialPeersRange>
            <non_blocking_send>true</non_blocking_send>
        </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="phaser_ros_localhost_peers" is_default_profile="true">
        <rtps>
            <builtin>
                <metatrafficUnicastLocatorList>
                    <locator><udpv4><address>0.0.0.0</address></udpv4></locator>
                </metatrafficUnicastLocatorList>
                <initialPeersList>
                    <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
                </initialPeersList>
            </builtin>
            <userTransports>
                <transport_id>phaser_ros_udpv4</transport_id>
            </userTransports>
            <useBuiltinTransports>false</useBuiltinTransports>
        </rtps>
    </participant>
</profiles>

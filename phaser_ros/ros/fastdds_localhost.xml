<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of the phaser_ros nodes for localhost discovery (Fast DDS
  2.14, ROS 2 Jazzy): UDPv4 on the loopback interface only, no shared memory.

  Why: a shared-memory writer that opens the port of a participant whose
  process died (SIGKILL, os._exit) or whose listener is idle runs the port
  health check, which sleeps a third of healthy_check_timeout_ms (333 ms with
  the default 1000 ms, a value set by whoever created the port, not by us) in
  the publishing thread, with the participant's send mutex held
  (eProsima/Fast-DDS issue 6535). The fixed-rate loops publish every cycle, so
  such a wait is a loop stall. UDP on loopback has no such state.
  non_blocking_send: a full socket buffer drops a datagram (the control topics
  are best effort) instead of blocking the loop thread.
  maxInitialPeersRange 32: the initial peer 127.0.0.1 without a port stands
  for the discovery ports of participant ids 0 .. range-1, and Fast DDS's
  default range is 4: two participants of ids >= 4 on one host never announce
  themselves to each other (8 processes: ids 4-7 saw 5 of the 8 nodes; with
  32 every one saw all 8).

  Localhost discovery as rmw_fastrtps does it for
  ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (unicast metatraffic on 127.0.0.1,
  no multicast, 127.0.0.1 as initial peer), done here because rmw_fastrtps
  8.4 puts shared memory back for LOCALHOST (also when the user set
  FASTDDS_BUILTIN_TRANSPORTS=UDPv4: measured, the segments are mapped);
  phaser_ros.ros.runtime.configure_middleware therefore hands rmw SUBNET
  together with this profile. Peers with the default transports
  (shared memory + UDP) reach the nodes over UDP.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
    <transport_descriptors>
        <transport_descriptor>
            <transport_id>phaser_ros_udpv4_loopback</transport_id>
            <type>UDPv4</type>
            <maxInitialPeersRange>32</maxInitialPeersRange>
            <non_blocking_send>true</non_blocking_send>
            <interfaceWhiteList>
                <address>127.0.0.1</address>
            </interfaceWhiteList>
        </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="phaser_ros_localhost" is_default_profile="true">
        <rtps>
            <builtin>
                <metatrafficUnicastLocatorList>
                    <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
                </metatrafficUnicastLocatorList>
                <initialPeersList>
                    <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
                </initialPeersList>
            </builtin>
            <userTransports>
                <transport_id>phaser_ros_udpv4_loopback</transport_id>
            </userTransports>
            <useBuiltinTransports>false</useBuiltinTransports>
        </rtps>
    </participant>
</profiles>

<?xml version="1.0" encoding="UTF-8" ?>
<!--
  nac_ros' default Fast DDS profile: DDS traffic stays on this machine (docs/ARCHITECTURE.md, "DDS").
  Shared memory between processes, UDP only on 127.0.0.1 (no socket on any other interface, no
  multicast), discovery by unicast to the loopback peers. Every nac_ros node and nac-loop load it unless
  FASTDDS_DEFAULT_PROFILES_FILE / FASTRTPS_DEFAULT_PROFILES_FILE is already set, or NAC_ROS_DDS=network /
  the node parameter dds_network:=true asks for the rmw's own defaults (a robot on another host).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>nac_ros_shm</transport_id>
      <type>SHM</type>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>nac_ros_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
      <!-- initial peers cover participant ids 0..63 on this host: more than 4 processes find each other -->
      <maxInitialPeersRange>64</maxInitialPeersRange>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="nac_ros_loopback" is_default_profile="true">
    <rtps>
      <useBuiltinTransports>false</useBuiltinTransports>
      <userTransports>
        <transport_id>nac_ros_shm</transport_id>
        <transport_id>nac_ros_udp_loopback</transport_id>
      </userTransports>
      <builtin>
        <metatrafficUnicastLocatorList>
          <locator>
            <udpv4>
              <address>127.0.0.1</address>
            </udpv4>
          </locator>
        </metatrafficUnicastLocatorList>
        <initialPeersList>
          <locator>
            <udpv4>
              <address>127.0.0.1</address>
            </udpv4>
          </locator>
        </initialPeersList>
      </builtin>
      <defaultUnicastLocatorList>
        <locator>
          <udpv4>
            <address>127.0.0.1</address>
          </udpv4>
        </locator>
      </defaultUnicastLocatorList>
    </rtps>
  </participant>
</profiles>

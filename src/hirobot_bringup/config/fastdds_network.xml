<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for a hirobot graph spread over several machines: export
  FASTRTPS_DEFAULT_PROFILES_FILE=<this file> and ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET before starting.
  Same 8 MiB shared-memory segment as fastdds.xml; UDPv4 on every interface reaches the other machines.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>hirobot_shm</transport_id>
      <type>SHM</type>
      <segment_size>8388608</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>hirobot_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="hirobot_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>hirobot_shm</transport_id>
        <transport_id>hirobot_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>

<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for the hirobot graph on one machine (the default: FASTRTPS_DEFAULT_PROFILES_FILE,
  set by scripts/env.bash and the launcher). The default shared-memory segment is 512 KiB: larger
  samples (several 224x224 RGB frames in flight, long action chunks) fragment and best-effort readers
  then drop them. An 8 MiB segment keeps every hirobot message in one piece. UDP is limited to the
  loopback interface, so nothing leaves the machine; fastdds_network.xml is the same profile with UDP
  on every interface, for a graph spread over several machines.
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
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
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

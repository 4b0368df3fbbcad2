<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of the hirobot graph (FASTRTPS_DEFAULT_PROFILES_FILE, set by scripts/env.bash and
  the launcher). Transports stay Fast DDS's built-in ones (shared memory + UDP): replacing them with
  user transports made discovery on this machine take up to 2.5 s instead of 0.2 s. Built-in shared
  memory uses 512 KiB segments; hirobot keeps every message well below (a 224x224 RGB frame is
  147 KiB), so nothing fragments.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <!-- Reliable writers announce what they sent every 100 ms instead of every 3 s, so a lost sample
       is repaired quickly and a short-lived publisher (hirobot say) gets its acknowledgements fast. -->
  <data_writer profile_name="hirobot_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>100000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>

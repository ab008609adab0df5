<?xml version="1.0" encoding="UTF-8" ?>
<!-- The Fast DDS defaults of every AOPE process (aope_interfaces_py.params.default_discovery_to_localhost sets
     FASTRTPS_DEFAULT_PROFILES_FILE to this file unless the user set it). A reliable writer learns that a
     subscriber has its last samples only from the acknowledgement that answers its next heartbeat: with the
     default period of 3 s, a simulator waiting at its end for every subscriber's acknowledgement waited ~2.9 s
     (measured); with 50 ms it waits at most about that. Heartbeats go out only while samples are unacknowledged. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <!-- Discovery: a participant that starts finds the others through its initial announcements, or else through
       their periodic ones (every 3 s by default: a node whose start-up announcements went unheard under load
       was found 2.7 s late, measured). Announcing every 0.25 s (1 s of them every 50 ms at the start) bounds
       that wait; on loopback the cost is a few small packets per second and participant. -->
  <participant profile_name="aope_participant" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseAnnouncement><sec>0</sec><nanosec>250000000</nanosec></leaseAnnouncement>
          <initialAnnouncements>
            <count>20</count>
            <period><sec>0</sec><nanosec>50000000</nanosec></period>
          </initialAnnouncements>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <data_writer profile_name="aope_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>

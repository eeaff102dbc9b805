<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile for large swarms on one host: UDPv4 only (no shared-memory transport).
     With many participants the SHM transport's port lock files collide ("Failed init_port ...
     open_and_lock_file failed") and some participants never match; UDP on loopback does not.
     dcc-swarm sets FASTRTPS_DEFAULT_PROFILES_FILE to this file above 32 agents processes.
     mutation_tries: a participant takes the first free metatraffic port of its domain, trying at most this many;
     Fast DDS's default (100) leaves the 101st participant on a host without one (it never matches). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>dcc_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="dcc_udp_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>dcc_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <mutation_tries>1000</mutation_tries>
      </builtin>
    </rtps>
  </participant>
</profiles>

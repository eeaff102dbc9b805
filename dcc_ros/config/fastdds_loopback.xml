<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile of a swarm on one host (dcc-swarm sets FASTRTPS_DEFAULT_PROFILES_FILE to it unless one is set):
     UDPv4 on the loopback interface only, no shared-memory transport.
     Why no SHM: a participant killed while it opens an SHM port (a crashed or SIGKILLed agent, a respawn, Ctrl-C at
     start) can leave a segment that every later participant of that domain waits on forever inside node
     creation, with nothing in any log. UDP ports close with the process. The loopback whitelist confines
     discovery and data to this host as ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST would; dcc-swarm turns LOCALHOST
     into SUBNET for its children, because under LOCALHOST rmw_fastrtps replaces the profile's transports with
     its own (SHM included).
     mutation_tries: a participant takes the first free metatraffic port of its domain, trying at most this many;
     Fast DDS's default (100) leaves the 101st participant on a host without one (it never matches).
     Socket buffers of 4 MiB (Linux caps them at net.core.rmem_max / wmem_max): with the default 208 KiB the
     discovery server's receive queue stands full while 100+ participants announce their endpoints, and what
     overflows waits for the next resend. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>dcc_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="dcc_udp_participant" is_default_profile="true">
    <rtps>
      <sendSocketBufferSize>4194304</sendSocketBufferSize>
      <listenSocketBufferSize>4194304</listenSocketBufferSize>
      <userTransports>
        <transport_id>dcc_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <mutation_tries>1000</mutation_tries>
      </builtin>
    </rtps>
  </participant>
  <!-- The discovery server dcc-swarm starts (fast-discovery-server -x dcc_discovery_server@THIS_FILE): the same
       buffers; its id, address and port come from its flags. The tool opens Fast DDS's builtin transports whatever
       the transports below say, so dcc-swarm also sets FASTDDS_BUILTIN_TRANSPORTS=UDPv4 (no SHM) for it. -->
  <participant profile_name="dcc_discovery_server">
    <rtps>
      <sendSocketBufferSize>4194304</sendSocketBufferSize>
      <listenSocketBufferSize>4194304</listenSocketBufferSize>
      <userTransports>
        <transport_id>dcc_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <discovery_config>
          <discoveryProtocol>SERVER</discoveryProtocol>
          <!-- A short lease: a SIGKILLed server is seen gone within 4 s, so a server started again after that
               (dcc-swarm waits SERVER_RESTART_AFTER_S) is a new participant to every client. Restarted within the
               lease, with the same GUID and its sequence numbers from 1 again, its news would be dropped as old. -->
          <leaseDuration><sec>4</sec></leaseDuration>
          <leaseAnnouncement><sec>1</sec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>

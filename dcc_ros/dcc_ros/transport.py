"""The Fast DDS transport of dcc_ros's processes: which profile file, and the environment that makes it hold.

A swarm on one host talks UDP over loopback without shared memory (config/fastdds_loopback.xml): a participant
killed while it creates its SHM port can leave a segment that every later participant of the domain waits on
forever inside node creation. `dcc-swarm` and the launch file both apply it through `profile_env`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

CONFIG = Path(__file__).resolve().parents[1] / "config"  # the source tree's (dcc_ros is installed editable)
LOOPBACK_PROFILE = CONFIG / "fastdds_loopback.xml"  # one host: UDP on 127.0.0.1, no SHM
# fast-discovery-server opens Fast DDS's builtin transports, SHM among them, whatever its profile's transports say
# (its profile's socket buffers do hold); a SIGKILLed server then leaves an 8 MiB segment in /dev/shm, and the
# hazard above. This variable is the one choice it keeps: UDP only.
SERVER_TRANSPORT_ENV = {"FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}
UDP_PROFILE = CONFIG / "fastdds_udp_only.xml"  # one host's share of a large swarm across hosts: UDP everywhere
PROFILES_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"
RANGE_ENV = "ROS_AUTOMATIC_DISCOVERY_RANGE"


def profile_env(profile: Path, env: Mapping[str, str]) -> dict[str, str]:
    """The variables to set so that `profile` holds for processes started with `env` (none if `env` names a
    profile already: the user's choice is kept)."""
    if PROFILES_ENV in env:
        return {}
    updates = {PROFILES_ENV: str(profile)}
    if env.get(RANGE_ENV) == "LOCALHOST":
        # Under LOCALHOST rmw_fastrtps replaces the profile's transports with its own (SHM included); the
        # loopback whitelist confines the swarm to the host just the same.
        updates[RANGE_ENV] = "SUBNET"
    return updates

"""Message authentication: an HMAC tag on every protocol message under the swarm key."""

from __future__ import annotations

import hmac
import os

from .keys import SWARM_KEY_ENV, SWARM_KEY_FILE_ENV, key_from_env

__all__ = ["SWARM_KEY_ENV", "SWARM_KEY_FILE_ENV", "MAC_SIZE", "bad_mac_kind", "swarm_key", "tag"]

# Without DDS security (SROS2), nothing binds a message to the process that published it. The swarm
# therefore signs every protocol message with an HMAC under a key shared by its members (DCC_SWARM_KEY,
# hex; dcc-swarm makes a fresh one per run): software on the same network without the key cannot
# inject, spoof or alter messages. It does not stop a member from impersonating another; SROS2 does.
MAC_SIZE = 16


def swarm_key() -> bytes | None:
    """This process's key: DCC_SWARM_KEY (hex), else the file DCC_SWARM_KEY_FILE names (mode 0600), else None."""
    return key_from_env(os.environ)


def bad_mac_kind(kind: str, key: bytes | None) -> str:
    """The drop kind of a message whose tag failed: a node without the key drops every signed message, and its
    one log line of that kind says so (it was started without the swarm's key, not attacked)."""
    return f"{kind}-bad-mac" if key is not None else f"{kind}-signed-but-this-node-has-no-swarm-key"


def tag(key: bytes, signed: bytes) -> bytes:
    """The MAC of a message's signed bytes (`dcc_ros.wire` builds them) under the swarm key."""
    return hmac.digest(key, signed, "sha256")[:MAC_SIZE]

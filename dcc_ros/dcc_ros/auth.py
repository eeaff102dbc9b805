"""Message authentication: an HMAC tag on every protocol message under the swarm key."""

from __future__ import annotations

import array
import hmac
import os
import struct

import numpy as np

from .keys import SWARM_KEY_ENV, SWARM_KEY_FILE_ENV, key_from_env

__all__ = ["SWARM_KEY_ENV", "SWARM_KEY_FILE_ENV", "bad_mac_kind", "sign", "swarm_key", "verify"]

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


def _fields(kind: str, msg) -> bytes:  # noqa: ANN001 - any of the four protocol messages
    if kind == "request":
        head = struct.pack("<IIHH?bb", msg.episode_id, msg.step, msg.sender_id, msg.receiver_id, msg.requested,
                           msg.dx, msg.dy)
        return b"Q" + head + np.asarray(msg.message, dtype=np.float32).tobytes()
    if kind == "reply":
        head = struct.pack("<IIHHbb", msg.episode_id, msg.step, msg.sender_id, msg.receiver_id, msg.dx, msg.dy)
        return b"R" + head + np.asarray(msg.message, dtype=np.float32).tobytes()
    if kind == "action":
        head = struct.pack("<IIHB", msg.episode_id, msg.step, msg.agent_id, msg.action)
        shield = struct.pack("<b3xIIH", msg.proposed_action, msg.shield_messages, msg.shield_bytes,
                             msg.shield_rounds)
        return (b"A" + head + np.asarray(msg.q_values, dtype=np.float32).tobytes()
                + np.asarray(msg.requested_ids, dtype=np.uint16).tobytes() + shield)
    if kind == "shield":
        head = struct.pack("<IIHHBB", msg.episode_id, msg.step, msg.sender_id, msg.receiver_id, msg.kind, msg.round)
        return b"S" + head + bytes(msg.data)
    head = struct.pack("<IIHiiiib", msg.episode_id, msg.step, msg.agent_id, msg.cell_x, msg.cell_y, msg.goal_x,
                       msg.goal_y, msg.previous_action)
    return (b"O" + head + bytes(msg.fov) + np.asarray(msg.neighbor_ids, dtype=np.uint16).tobytes()
            + np.asarray(msg.neighbor_dx, dtype=np.int8).tobytes()
            + np.asarray(msg.neighbor_dy, dtype=np.int8).tobytes()
            + b"L" + np.asarray(msg.lost_ids, dtype=np.uint16).tobytes())


def sign(key: bytes | None, kind: str, msg) -> None:  # noqa: ANN001
    """Set msg.mac (kind: observation, request, reply, action); no-op without a key."""
    if key is not None:
        msg.mac = array.array("B", hmac.digest(key, _fields(kind, msg), "sha256")[:MAC_SIZE])


def verify(key: bytes | None, kind: str, msg) -> bool:  # noqa: ANN001
    """True when authentication is off and the message unsigned, or the MAC matches."""
    if key is None:
        return not bytes(msg.mac)
    try:
        expected = hmac.digest(key, _fields(kind, msg), "sha256")[:MAC_SIZE]
    except (struct.error, ValueError, TypeError):
        return False
    return hmac.compare_digest(bytes(msg.mac), expected)

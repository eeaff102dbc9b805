"""The protocol messages as rclpy objects: the path `dcc_ros.wire` replaces on the nodes, kept for the benchmark that
compares the two and for the tests, where `signed_fields` (the signed bytes rebuilt from a message object's fields)
checks `wire`'s layout by a different route. No node imports this module.
"""

from __future__ import annotations

import array
import hmac
import struct
from collections.abc import Iterable

import numpy as np
from dcc_msgs.msg import Observation

from dcc_ros.auth import tag
from dcc_ros.wire import AgentObservation, checked_observation


def float_array(values: np.ndarray) -> array.array:
    """A float32 vector in the form rclpy copies fastest into a float32[] field."""
    return array.array("f", np.ascontiguousarray(values, dtype=np.float32).tobytes())


def vector_of(field: array.array | list[float]) -> np.ndarray:
    if isinstance(field, array.array):
        return np.frombuffer(field, dtype=np.float32)
    return np.asarray(field, dtype=np.float32)


def encode_observation(episode_id: int, step: int, agent_id: int, fov: np.ndarray, cell: np.ndarray,
                       goal: np.ndarray, previous_action: int, neighbor_ids: np.ndarray,
                       neighbor_offsets: np.ndarray, lost_ids: Iterable[int] = ()) -> Observation:
    msg = Observation()
    msg.episode_id, msg.step, msg.agent_id = int(episode_id), int(step), int(agent_id)
    msg.fov = array.array("B", np.ascontiguousarray(fov, dtype=np.uint8).tobytes())
    msg.cell_x, msg.cell_y = int(cell[0]), int(cell[1])
    msg.goal_x, msg.goal_y = int(goal[0]), int(goal[1])
    msg.previous_action = int(previous_action)
    msg.neighbor_ids = array.array("H", np.asarray(neighbor_ids, dtype=np.uint16).tobytes())
    off = np.asarray(neighbor_offsets, dtype=np.int8).reshape(-1, 2)
    msg.neighbor_dx = array.array("b", off[:, 0].tobytes())
    msg.neighbor_dy = array.array("b", off[:, 1].tobytes())
    msg.lost_ids = array.array("H", sorted(int(i) for i in lost_ids))
    return msg


def decode_observation(msg: Observation) -> AgentObservation:
    """Decode and validate; raises ValueError naming the problem."""
    return checked_observation(msg.episode_id, msg.step, msg.agent_id, bytes(msg.fov), msg.neighbor_ids,
                               msg.neighbor_dx, msg.neighbor_dy, (msg.cell_x, msg.cell_y), (msg.goal_x, msg.goal_y),
                               msg.previous_action, msg.lost_ids)


def signed_fields(kind: str, msg) -> bytes:  # noqa: ANN001 - any of the four protocol messages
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
        msg.mac = array.array("B", tag(key, signed_fields(kind, msg)))


def verify(key: bytes | None, kind: str, msg) -> bool:  # noqa: ANN001
    """True when authentication is off and the message unsigned, or the MAC matches."""
    if key is None:
        return not bytes(msg.mac)
    try:
        expected = tag(key, signed_fields(kind, msg))
    except (struct.error, ValueError, TypeError):
        return False
    return hmac.compare_digest(bytes(msg.mac), expected)

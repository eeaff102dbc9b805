"""The per-step dcc_msgs messages straight to and from their CDR bytes, without rclpy's Python messages.

rclpy turns every message it takes into a Python object field by field and every message it publishes back
into C; on the swarm's per-step path that costs more CPU than the policy itself. A subscription created
with ``raw=True`` hands its callback the serialized bytes and ``Publisher.publish`` accepts ``bytes``, so
the agents and the simulator decode the few fields they need into numpy views and publish bytes built
here.

The layout is what Fast DDS writes for these types (XCDR1, little endian): a 4-byte encapsulation header
``00 01 00 00``, then the fields in .msg order, each aligned to its own size (at most 4 here) relative to
the payload start; a string or sequence is a uint32 count followed by its elements (a string's count
includes its NUL). Padding is zero here; Fast-CDR leaves whatever was in its buffer.

Every message carries an HMAC (`auth.MAC_SIZE` bytes of HMAC-SHA256 under the swarm key) of its `signed`
bytes: the message's kind letter (O, Q, R, A, S) and its fields as packed little-endian values, sliced out of
the CDR payload where they lie that way (each encoder and decoder below builds them). This module is the one
description of that layout and of the Observation's content (`AgentObservation`, `checked_observation`).
"""

from __future__ import annotations

import hmac
import struct
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from dcc_core.policy.protocol import HIDDEN_SIZE
from dcc_core.world.grid import FOV_RADIUS, OBS_SHAPE

from .auth import MAC_SIZE, tag

ENCAPSULATION = b"\x00\x01\x00\x00"  # CDR_LE, XCDR1, no options: what Fast DDS writes on this platform
_HEADER = struct.Struct("<iII")  # stamp.sec, stamp.nanosec, frame_id's length (1: the empty string)
_U32 = struct.Struct("<I")
_REQ = struct.Struct("<IIHH?bb")  # episode_id, step, sender_id, receiver_id, requested, dx, dy (15 bytes)
_REP = struct.Struct("<IIHHbb")  # episode_id, step, sender_id, receiver_id, dx, dy (14 bytes)
_ACT = struct.Struct("<IIHB")  # episode_id, step, agent_id, action (11 bytes)
_OBS_IDS = struct.Struct("<IIH")  # episode_id, step, agent_id (10 bytes)
_OBS_CELLS = struct.Struct("<iiiib")  # cell_x, cell_y, goal_x, goal_y, previous_action (17 bytes)
_F32 = struct.Struct("<f")
_ACT_SHIELD = struct.Struct("<b3xIIH")  # proposed_action, shield_messages, shield_bytes, shield_rounds (15 bytes)
_SHIELD = struct.Struct("<IIHHBB")  # episode_id, step, sender_id, receiver_id, kind, round (14 bytes)
_MAC_SEQ = _U32.pack(MAC_SIZE)
_NO_MAC = _U32.pack(0)
MESSAGE_SIZE = HIDDEN_SIZE  # a message is one hidden-state vector
FOV_LEN = int(np.prod(OBS_SHAPE))


class WireError(ValueError):
    """A buffer that is not a well-formed message of the expected type."""


@dataclass
class AgentObservation:
    """The decoded content of one Observation message."""

    episode_id: int
    step: int
    agent_id: int
    fov: np.ndarray  # (6, 9, 9) float32
    cell: tuple[int, int]
    goal: tuple[int, int]
    previous_action: int
    neighbor_ids: np.ndarray  # (k,) int64, ascending
    neighbor_offsets: np.ndarray  # (k, 2) int64, neighbour - self
    lost_ids: frozenset[int] = frozenset()  # agents declared lost: not waited for


def checked_observation(episode_id: int, step: int, agent_id: int, fov: bytes, neighbor_ids: np.ndarray,
                        neighbor_dx: np.ndarray, neighbor_dy: np.ndarray, cell: tuple[int, int],
                        goal: tuple[int, int], previous_action: int, lost_ids: Iterable[int]) -> AgentObservation:
    """An Observation's fields, validated and converted; raises ValueError naming the problem. Also the check of
    `dcc_ros.bench.rclpy_codec`'s rclpy message path."""
    fov_cells = np.frombuffer(fov, dtype=np.uint8)
    if fov_cells.size != FOV_LEN:
        raise ValueError(f"fov has {fov_cells.size} values, expected {FOV_LEN}")
    if fov_cells.max(initial=0) > 1:
        raise ValueError("fov holds values other than 0/1")
    k = len(neighbor_ids)
    if not (k == len(neighbor_dx) == len(neighbor_dy)):
        raise ValueError("neighbor_ids/dx/dy lengths differ")
    if k:
        ids = np.asarray(neighbor_ids, dtype=np.int64)
        offsets = np.stack([np.asarray(neighbor_dx), np.asarray(neighbor_dy)], axis=1).astype(np.int64)
        if np.abs(offsets).max() > FOV_RADIUS:
            raise ValueError("a neighbour offset lies outside the field of view")
        if k > 1 and np.any(np.diff(ids) <= 0):
            raise ValueError("neighbor_ids are not strictly ascending")
    else:  # most agent-steps: nobody in view
        ids, offsets = np.zeros(0, np.int64), np.zeros((0, 2), np.int64)
    if not -1 <= previous_action <= 4:
        raise ValueError(f"previous_action {previous_action} out of range")
    return AgentObservation(
        episode_id=episode_id, step=step, agent_id=agent_id, fov=fov_cells.reshape(OBS_SHAPE).astype(np.float32),
        cell=cell, goal=goal, previous_action=previous_action, neighbor_ids=ids, neighbor_offsets=offsets,
        lost_ids=frozenset(lost_ids))


# --- encoding ----------------------------------------------------------------------------------------------
def header(sec: int, nanosec: int) -> bytes:
    """Encapsulation plus a std_msgs/Header with an empty frame_id: 20 bytes, the body starts 4-aligned."""
    return ENCAPSULATION + _HEADER.pack(sec, nanosec, 1) + b"\x00\x00\x00\x00"


def sign_fields(key: bytes | None, signed: bytes) -> bytes:
    """The mac field's CDR (count and bytes) for `signed`; empty without a key."""
    if key is None:
        return _NO_MAC
    return _MAC_SEQ + tag(key, signed)


def mac_ok(key: bytes | None, signed: bytes, mac: bytes) -> bool:
    """True when `mac` is the tag of `signed` under `key`, or when authentication is off and the message unsigned:
    a node without the key cannot tell a signed message genuine, so it drops it."""
    if key is None:
        return not mac
    return hmac.compare_digest(mac, tag(key, signed))


def f32_bytes(values: np.ndarray) -> bytes:
    return np.ascontiguousarray(values, dtype="<f4").tobytes()


def encode_request(head: bytes, key: bytes | None, episode_id: int, step: int, sender_id: int, receiver_id: int,
                   requested: bool, dx: int, dy: int, vector: bytes) -> bytes:
    """A dcc_msgs/Request; `head` from `header`, `vector` the float32 message's bytes (b"" for a decline)."""
    fields = _REQ.pack(episode_id, step, sender_id, receiver_id, requested, dx, dy)
    return b"".join((head, fields, b"\x00", _U32.pack(len(vector) // 4), vector,
                     sign_fields(key, b"Q" + fields + vector)))


def encode_reply(head: bytes, key: bytes | None, episode_id: int, step: int, sender_id: int, receiver_id: int,
                 dx: int, dy: int, vector: bytes) -> bytes:
    """A dcc_msgs/Reply; `vector` the float32 message's bytes."""
    fields = _REP.pack(episode_id, step, sender_id, receiver_id, dx, dy)
    return b"".join((head, fields, b"\x00\x00", _U32.pack(len(vector) // 4), vector,
                     sign_fields(key, b"R" + fields + vector)))


def _pad4(n: int) -> bytes:
    return b"\x00" * (-n % 4)


def encode_action(head: bytes, key: bytes | None, episode_id: int, step: int, agent_id: int, action: int,
                  q_values: bytes, requested_ids: list[int], timed_out_ids: list[int], compute_ms: float,
                  proposed_action: int = -1, shield_messages: int = 0, shield_bytes: int = 0,
                  shield_rounds: int = 0) -> bytes:
    """A dcc_msgs/Action; `q_values` the float32 Q values' bytes."""
    fields = _ACT.pack(episode_id, step, agent_id, action)
    requested = struct.pack(f"<{len(requested_ids)}H", *requested_ids)
    timed_out = struct.pack(f"<{len(timed_out_ids)}H", *timed_out_ids)
    shield = _ACT_SHIELD.pack(proposed_action, shield_messages, shield_bytes, shield_rounds)
    return b"".join((head, fields, b"\x00", _U32.pack(len(q_values) // 4), q_values,
                     _U32.pack(len(requested_ids)), requested, _pad4(len(requested)),
                     _U32.pack(len(timed_out_ids)), timed_out, _pad4(len(timed_out)), _F32.pack(compute_ms),
                     shield, b"\x00\x00",
                     sign_fields(key, b"A" + fields + q_values + requested + shield)))


def encode_shield(head: bytes, key: bytes | None, episode_id: int, step: int, sender_id: int, receiver_id: int,
                  kind: int, rnd: int, data: bytes) -> bytes:
    """A dcc_msgs/ShieldMessage; `data` from `dcc_core.planning.distributed_shield.encode_payload`."""
    fields = _SHIELD.pack(episode_id, step, sender_id, receiver_id, kind, rnd)
    return b"".join((head, fields, b"\x00\x00", _seq(data), sign_fields(key, b"S" + fields + data)))


def _seq(data: bytes, itemsize: int = 1) -> bytes:
    """A sequence (count, elements), followed by the padding that 4-aligns the next field."""
    return _U32.pack(len(data) // itemsize) + data + _pad4(len(data))


def encode_observation(head: bytes, key: bytes | None, episode_id: int, step: int, agent_id: int, fov: np.ndarray,
                       cell: np.ndarray, goal: np.ndarray, previous_action: int, neighbor_ids: np.ndarray,
                       neighbor_offsets: np.ndarray, lost_ids: list[int]) -> bytes:
    """A dcc_msgs/Observation: fov as 0/1 bytes, neighbour ids ascending with their offsets (neighbour - self)."""
    ids_fields = _OBS_IDS.pack(episode_id, step, agent_id)
    fov_b = np.ascontiguousarray(fov, dtype=np.uint8).tobytes()
    cells = _OBS_CELLS.pack(int(cell[0]), int(cell[1]), int(goal[0]), int(goal[1]), previous_action)
    ids = np.asarray(neighbor_ids, dtype="<u2").tobytes()
    off = np.asarray(neighbor_offsets, dtype=np.int8).reshape(-1, 2)
    dx, dy = off[:, 0].tobytes(), off[:, 1].tobytes()
    lost = struct.pack(f"<{len(lost_ids)}H", *lost_ids)
    signed = b"".join((b"O", ids_fields, cells, fov_b, ids, dx, dy, b"L", lost))
    return b"".join((head, ids_fields, b"\x00\x00", _seq(fov_b), cells, b"\x00\x00\x00", _seq(ids, 2), _seq(dx),
                     _seq(dy), _seq(lost, 2), sign_fields(key, signed)))


# --- decoding ----------------------------------------------------------------------------------------------
def _body(data: bytes) -> int:
    """Check the encapsulation, skip the Header; the offset of the first field after it (4-aligned)."""
    if len(data) < 20 or data[:2] != b"\x00\x01":
        raise WireError("not little-endian CDR" if len(data) >= 20 else f"{len(data)} bytes, too short")
    (n,) = _U32.unpack_from(data, 12)
    end = 16 + n
    if n < 1 or end > len(data) or data[end - 1] != 0:
        raise WireError("bad header frame_id")
    return (end + 3) & ~3


def _seq_at(data: bytes, pos: int, itemsize: int) -> tuple[int, int, int]:
    """A sequence's (count, first byte, end) at `pos` (4-aligned first)."""
    pos = (pos + 3) & ~3
    if pos + 4 > len(data):
        raise WireError("truncated")
    (count,) = _U32.unpack_from(data, pos)
    end = pos + 4 + count * itemsize
    if end > len(data):
        raise WireError("sequence runs past the end")
    return count, pos + 4, end


def _mac_at(data: bytes, pos: int) -> bytes:
    _, start, end = _seq_at(data, pos, 1)
    return data[start:end]


@dataclass(slots=True)
class WireRequest:
    episode_id: int
    step: int
    sender_id: int
    receiver_id: int
    requested: bool
    dx: int
    dy: int
    message: np.ndarray  # float32, a read-only view of the received bytes
    signed: bytes  # what the mac covers
    mac: bytes


@dataclass(slots=True)
class WireReply:
    episode_id: int
    step: int
    sender_id: int
    receiver_id: int
    dx: int
    dy: int
    message: np.ndarray
    signed: bytes
    mac: bytes


@dataclass(slots=True)
class WireAction:
    episode_id: int
    step: int
    agent_id: int
    action: int
    q_values: np.ndarray  # float32
    requested_ids: np.ndarray  # uint16
    timed_out_ids: np.ndarray  # uint16
    compute_ms: float
    proposed_action: int
    shield_messages: int
    shield_bytes: int
    shield_rounds: int
    signed: bytes
    mac: bytes


@dataclass(slots=True)
class WireShield:
    episode_id: int
    step: int
    sender_id: int
    receiver_id: int
    kind: int
    round: int
    data: bytes
    signed: bytes
    mac: bytes


def _leading_fields(data: bytes, layout: struct.Struct) -> tuple[int, bytes, tuple]:
    """The fixed fields after the Header: (offset after them, their bytes, their values)."""
    pos = _body(data)
    if pos + layout.size > len(data):
        raise WireError("truncated")
    fields = data[pos:pos + layout.size]
    return pos + layout.size, fields, layout.unpack(fields)


def decode_shield(data: bytes) -> WireShield:
    pos, fields, (episode_id, step, sender, receiver, kind, rnd) = _leading_fields(data, _SHIELD)
    _, start, end = _seq_at(data, pos, 1)
    payload = data[start:end]
    return WireShield(episode_id, step, sender, receiver, kind, rnd, payload, b"S" + fields + payload,
                      _mac_at(data, end))


def decode_request(data: bytes) -> WireRequest:
    pos, fields, (episode_id, step, sender, receiver, _, dx, dy) = _leading_fields(data, _REQ)
    if fields[12] > 1:
        raise WireError("requested is not a bool")
    count, start, end = _seq_at(data, pos, 4)
    vector = data[start:end]
    return WireRequest(episode_id, step, sender, receiver, fields[12] == 1, dx, dy,
                       np.frombuffer(vector, dtype="<f4"), b"Q" + fields + vector, _mac_at(data, end))


def decode_reply(data: bytes) -> WireReply:
    pos, fields, (episode_id, step, sender, receiver, dx, dy) = _leading_fields(data, _REP)
    count, start, end = _seq_at(data, pos, 4)
    vector = data[start:end]
    return WireReply(episode_id, step, sender, receiver, dx, dy, np.frombuffer(vector, dtype="<f4"),
                     b"R" + fields + vector, _mac_at(data, end))


def decode_action(data: bytes) -> WireAction:
    pos, fields, (episode_id, step, agent_id, action) = _leading_fields(data, _ACT)
    _, q0, q1 = _seq_at(data, pos, 4)
    _, r0, r1 = _seq_at(data, q1, 2)
    _, t0, t1 = _seq_at(data, r1, 2)
    pos = (t1 + 3) & ~3
    if pos + 4 > len(data):
        raise WireError("truncated")
    (compute_ms,) = _F32.unpack_from(data, pos)
    if pos + 4 + _ACT_SHIELD.size > len(data):
        raise WireError("truncated")
    proposed, messages, nbytes, rounds = _ACT_SHIELD.unpack_from(data, pos + 4)
    shield = _ACT_SHIELD.pack(proposed, messages, nbytes, rounds)  # with zero padding, as the signer packs it
    q, requested = data[q0:q1], data[r0:r1]
    return WireAction(episode_id, step, agent_id, action, np.frombuffer(q, dtype="<f4"),
                      np.frombuffer(requested, dtype="<u2"), np.frombuffer(data[t0:t1], dtype="<u2"), compute_ms,
                      proposed, messages, nbytes, rounds, b"A" + fields + q + requested + shield,
                      _mac_at(data, pos + 4 + _ACT_SHIELD.size))


@dataclass(slots=True)
class WireObservation:
    """An Observation's raw parts; `observation()` checks and converts them (`checked_observation`)."""

    episode_id: int
    step: int
    agent_id: int
    cells: tuple[int, int, int, int, int]  # cell_x, cell_y, goal_x, goal_y, previous_action
    fov: bytes
    neighbor_ids: np.ndarray  # uint16
    neighbor_dx: np.ndarray  # int8
    neighbor_dy: np.ndarray  # int8
    lost_ids: np.ndarray  # uint16
    signed: bytes
    mac: bytes

    def observation(self) -> AgentObservation:
        """Validate and convert; raises ValueError naming the problem."""
        cx, cy, gx, gy, previous = self.cells
        return checked_observation(self.episode_id, self.step, self.agent_id, self.fov, self.neighbor_ids,
                                   self.neighbor_dx, self.neighbor_dy, (cx, cy), (gx, gy), previous,
                                   self.lost_ids.tolist())


def decode_observation(data: bytes) -> WireObservation:
    pos = _body(data)
    if pos + 10 > len(data):
        raise WireError("truncated")
    ids_fields = data[pos:pos + 10]
    episode_id, step, agent_id = _OBS_IDS.unpack(ids_fields)
    _, f0, f1 = _seq_at(data, pos + 10, 1)
    pos = (f1 + 3) & ~3
    if pos + 17 > len(data):
        raise WireError("truncated")
    cells_b = data[pos:pos + 17]
    cells = _OBS_CELLS.unpack(cells_b)
    _, i0, i1 = _seq_at(data, pos + 17, 2)
    _, x0, x1 = _seq_at(data, i1, 1)
    _, y0, y1 = _seq_at(data, x1, 1)
    _, l0, l1 = _seq_at(data, y1, 2)
    fov, ids, dx, dy, lost = data[f0:f1], data[i0:i1], data[x0:x1], data[y0:y1], data[l0:l1]
    signed = b"".join((b"O", ids_fields, cells_b, fov, ids, dx, dy, b"L", lost))
    return WireObservation(episode_id, step, agent_id, cells, fov, np.frombuffer(ids, dtype="<u2"),
                           np.frombuffer(dx, dtype=np.int8), np.frombuffer(dy, dtype=np.int8),
                           np.frombuffer(lost, dtype="<u2"), signed, _mac_at(data, l1))

"""Conversions between numpy arrays and the dcc_msgs fields: float vectors and the Observation."""

from __future__ import annotations

import array
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from dcc_msgs.msg import Observation

from dcc_core.policy.protocol import HIDDEN_SIZE
from dcc_core.world.grid import FOV_RADIUS, OBS_SHAPE

MESSAGE_SIZE = HIDDEN_SIZE  # a message is one hidden-state vector
FOV_LEN = int(np.prod(OBS_SHAPE))


def float_array(values: np.ndarray) -> array.array:
    """A float32 vector in the form rclpy copies fastest into a float32[] field."""
    return array.array("f", np.ascontiguousarray(values, dtype=np.float32).tobytes())


def vector_of(field: array.array | list[float]) -> np.ndarray:
    if isinstance(field, array.array):
        return np.frombuffer(field, dtype=np.float32)
    return np.asarray(field, dtype=np.float32)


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


def checked_observation(episode_id: int, step: int, agent_id: int, fov: bytes, neighbor_ids: np.ndarray,
                        neighbor_dx: np.ndarray, neighbor_dy: np.ndarray, cell: tuple[int, int],
                        goal: tuple[int, int], previous_action: int, lost_ids: Iterable[int]) -> AgentObservation:
    """An Observation's fields, validated and converted; raises ValueError naming the problem. Shared by the
    rclpy message path (`decode_observation`) and the raw CDR one (`wire`)."""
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


def decode_observation(msg: Observation) -> AgentObservation:
    """Decode and validate; raises ValueError naming the problem."""
    return checked_observation(msg.episode_id, msg.step, msg.agent_id, bytes(msg.fov), msg.neighbor_ids,
                               msg.neighbor_dx, msg.neighbor_dy, (msg.cell_x, msg.cell_y), (msg.goal_x, msg.goal_y),
                               msg.previous_action, msg.lost_ids)

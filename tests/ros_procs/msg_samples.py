"""Deterministic, non-trivial samples of every dcc_msgs type, and a field-by-field comparison.

Used by both ends of the two-process exchange test, so sender and receiver agree without sharing state.
"""

from __future__ import annotations

import numpy as np
from dcc_msgs.msg import Action, CommStats, EpisodeStatus, Observation, Reply, Request

TYPES = {"Observation": Observation, "Request": Request, "Reply": Reply, "Action": Action,
         "EpisodeStatus": EpisodeStatus, "CommStats": CommStats}


def sample(name: str) -> object:
    rng = np.random.default_rng(sum(map(ord, name)))
    msg = TYPES[name]()
    msg.header.frame_id = f"map/{name}"
    msg.header.stamp.sec = 1700000000
    msg.header.stamp.nanosec = 123456789
    msg.episode_id = 4242
    msg.step = 77
    if name == "Observation":
        msg.agent_id = 13
        msg.fov = rng.integers(0, 2, 6 * 9 * 9).astype(np.uint8).tolist()
        msg.cell_x, msg.cell_y, msg.goal_x, msg.goal_y = 17, 3, 39, 0
        msg.previous_action = 3
        msg.neighbor_ids = [2, 9, 40]
        msg.neighbor_dx = [-4, 0, 3]
        msg.neighbor_dy = [1, -2, 4]
        msg.lost_ids = [6, 63]
    elif name in ("Request", "Reply"):
        msg.sender_id, msg.receiver_id = 5, 61
        msg.dx, msg.dy = -3, 4
        msg.message = rng.standard_normal(256).astype(np.float32).tolist()
        if name == "Request":
            msg.requested = True
    elif name == "Action":
        msg.agent_id = 7
        msg.action = Action.LEFT
        msg.q_values = rng.standard_normal(5).astype(np.float32).tolist()
        msg.requested_ids = [1, 8]
        msg.timed_out_ids = [8]
        msg.compute_ms = 3.25
    elif name == "EpisodeStatus":
        msg.num_agents = 64
        msg.max_steps = 256
        msg.state = EpisodeStatus.RUNNING
        msg.agents_on_goal = 31
        msg.missing_ids = [4, 63]
        msg.lost_ids = [63]
        msg.rewards = rng.choice([-0.5, -0.075, 0.0, 3.0], 64).astype(np.float32).tolist()
    elif name == "CommStats":
        msg.requests, msg.declines, msg.replies, msg.messages = 11, 40, 11, 62
        msg.bytes = 2**33 + 5
        msg.requester_ids = [0, 0, 3, 9]
        msg.receiver_ids = [1, 2, 0, 63]
    return msg


def differences(expected: object, got: object) -> list[str]:
    """Names of the fields (recursively) whose values differ; empty when identical."""
    out: list[str] = []
    for field in expected.get_fields_and_field_types():
        a, b = getattr(expected, field), getattr(got, field)
        if hasattr(a, "get_fields_and_field_types"):
            out += [f"{field}.{d}" for d in differences(a, b)]
        elif not np.array_equal(np.asarray(a), np.asarray(b)):
            out.append(field)
    return out

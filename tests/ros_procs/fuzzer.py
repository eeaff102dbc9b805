"""A hostile node: learns the running episode from the swarm's own topics and floods it with forged,
malformed and replayed protocol messages. Prints a JSON count of what it sent by kind.

    python fuzzer.py NUM_AGENTS TOTAL_MESSAGES
"""

from __future__ import annotations

import copy
import json
import sys
import time
from collections import Counter

import numpy as np
import rclpy
from dcc_msgs.msg import Action, EpisodeStatus, Observation, Reply, Request

from dcc_ros.bench.rclpy_codec import float_array
from dcc_ros.qos import INBOX_QOS, LATCHED_QOS, WRITER_QOS
from dcc_ros.topics import STATUS_TOPIC, action_topic, observation_topic, reply_topic, request_topic


def main(n: int, total: int) -> int:
    rclpy.init()
    node = rclpy.create_node("fuzzer", namespace="intruder")
    rng = np.random.default_rng(7)
    state = {"episode": 0, "step": 0, "running": False, "done": False}
    neighbours: dict[int, list[tuple[int, int, int]]] = {}
    captured: list[tuple[str, int, object]] = []

    def on_status(msg: EpisodeStatus) -> None:
        state["episode"], state["step"] = msg.episode_id, msg.step
        state["running"] = msg.state == EpisodeStatus.RUNNING or (msg.state == EpisodeStatus.STARTING and msg.step == 0
                                                                   and msg.episode_id != 0)
        state["done"] = msg.state in (EpisodeStatus.SUCCEEDED, EpisodeStatus.TIMED_OUT, EpisodeStatus.ABORTED)

    def on_obs(i: int, msg: Observation) -> None:
        neighbours[i] = list(zip(msg.neighbor_ids, msg.neighbor_dx, msg.neighbor_dy, strict=True))
        if msg.step > 0:
            state["running"] = True

    def capture(kind: str, i: int, msg: object) -> None:
        if len(captured) < 2000:
            captured.append((kind, i, msg))

    node.create_subscription(EpisodeStatus, STATUS_TOPIC, on_status, LATCHED_QOS)
    req_pubs, rep_pubs, act_pubs, obs_pubs = {}, {}, {}, {}
    for i in range(n):
        node.create_subscription(Observation, observation_topic(i), lambda m, i=i: on_obs(i, m), LATCHED_QOS)
        node.create_subscription(Request, request_topic(i), lambda m, i=i: capture("request", i, m), INBOX_QOS)
        node.create_subscription(Reply, reply_topic(i), lambda m, i=i: capture("reply", i, m), INBOX_QOS)
        req_pubs[i] = node.create_publisher(Request, request_topic(i), WRITER_QOS)
        rep_pubs[i] = node.create_publisher(Reply, reply_topic(i), WRITER_QOS)
        act_pubs[i] = node.create_publisher(Action, action_topic(i), WRITER_QOS)
        obs_pubs[i] = node.create_publisher(Observation, observation_topic(i), WRITER_QOS)

    sent: Counter[str] = Counter()
    kinds = ["forged-neighbour-request", "forged-neighbour-reply", "unknown-sender", "wrong-receiver",
             "wrong-episode", "stale-step", "future-step", "bad-length", "nan", "inf", "bad-offset",
             "forged-action", "action-out-of-range", "forged-observation", "replay"]
    deadline = time.monotonic() + 600
    while sum(sent.values()) < total and not state["done"] and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.002)
        if not state["running"] or not neighbours:
            continue
        for _ in range(5):
            kind = kinds[int(rng.integers(len(kinds)))]
            receiver = int(rng.integers(n))
            nbrs = neighbours.get(receiver) or [(int((receiver + 1) % n), 1, 0)]
            sender, dx, dy = nbrs[int(rng.integers(len(nbrs)))]
            ep, step = state["episode"], state["step"]
            vec = rng.standard_normal(256).astype(np.float32)
            if kind == "replay":
                if not captured:
                    continue
                what, to, msg = captured[int(rng.integers(len(captured)))]
                (req_pubs if what == "request" else rep_pubs)[to].publish(copy.deepcopy(msg))
                sent[kind] += 1
                continue
            if kind in ("forged-action", "action-out-of-range"):
                act = Action(episode_id=ep, step=step, agent_id=receiver,
                             action=int(rng.integers(5)) if kind == "forged-action" else int(rng.integers(5, 256)))
                act.q_values = float_array(rng.standard_normal(5))
                act_pubs[receiver].publish(act)
                sent[kind] += 1
                continue
            if kind == "forged-observation":
                obs = Observation(episode_id=ep, step=step + 1, agent_id=receiver, previous_action=int(rng.integers(5)))
                obs.fov = rng.integers(0, 2, 486).astype(np.uint8).tolist()
                obs_pubs[receiver].publish(obs)
                sent[kind] += 1
                continue
            msg = Request() if kind != "forged-neighbour-reply" else Reply()
            msg.episode_id, msg.step, msg.sender_id, msg.receiver_id = ep, step, int(sender), receiver
            msg.dx, msg.dy = -int(dx), -int(dy)  # receiver - sender, as a real neighbour would send
            if isinstance(msg, Request):
                msg.requested = True
            msg.message = float_array(vec)
            if kind == "unknown-sender":
                msg.sender_id = 60000
            elif kind == "wrong-receiver":
                msg.receiver_id = (receiver + 1) % n
            elif kind == "wrong-episode":
                msg.episode_id = ep ^ 0x5A5A5A5
            elif kind == "stale-step":
                msg.step = max(0, step - 1)
            elif kind == "future-step":
                msg.step = step + 1
            elif kind == "bad-length":
                msg.message = float_array(vec[: int(rng.integers(0, 255))])
            elif kind == "nan":
                vec[3] = np.nan
                msg.message = float_array(vec)
            elif kind == "inf":
                vec[7] = np.inf
                msg.message = float_array(vec)
            elif kind == "bad-offset":
                msg.dx, msg.dy = 9, -9
            msg.mac = rng.integers(0, 256, 16).astype(np.uint8).tolist()
            (rep_pubs if isinstance(msg, Reply) else req_pubs)[receiver].publish(msg)
            sent[kind] += 1
    print(json.dumps({"sent": sum(sent.values()), "by_kind": dict(sent)}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1]), int(sys.argv[2])))

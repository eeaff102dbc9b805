"""Agent 2 as a neighbour whose channel to agent 1 opens late, or never speaks: `late_peer.py DELAY_S|silent`.

It plays the simulator for a real agent 1 (one observation, agent 2 in view) and agent 2 itself. With DELAY_S
it creates its publisher to agent 1's request inbox only DELAY_S seconds after the observation went out and
sends its request then; with `silent` the publisher exists (matched) from the start and never sends. It
replies if agent 1 asks it, and prints agent 1's action as `ACTION timed_out=[...] requested=[...] ms=...`.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import rclpy
from dcc_msgs.msg import Action, Observation, Reply, Request

from dcc_ros import wire
from dcc_ros.auth import swarm_key
from dcc_ros.qos import INBOX_QOS, LATCHED_QOS, WRITER_QOS
from dcc_ros.topics import action_topic, observation_topic, reply_topic, request_topic
from dcc_ros.wire import FOV_LEN

EPISODE, STEP, AGENT, PEER = 9001, 0, 1, 2
OFFSET = (1, 0)  # the peer's cell minus agent 1's


def main(delay: str, timeout_s: float = 60.0) -> int:
    rclpy.init()
    node = rclpy.create_node(f"dcc_agent_{PEER}", namespace=f"/agent_{PEER}")
    key = swarm_key()
    got: dict[str, list] = {"action": [], "request": []}
    obs_pub = node.create_publisher(Observation, observation_topic(AGENT), LATCHED_QOS)
    node.create_subscription(Action, action_topic(AGENT), lambda d: got["action"].append(wire.decode_action(d)),
                             INBOX_QOS, raw=True)
    node.create_subscription(Request, request_topic(PEER), lambda d: got["request"].append(wire.decode_request(d)),
                             INBOX_QOS, raw=True)
    silent = delay == "silent"
    request_pub = node.create_publisher(Request, request_topic(AGENT), WRITER_QOS) if silent else None
    deadline = time.monotonic() + timeout_s
    while obs_pub.get_subscription_count() == 0 or (silent and request_pub.get_subscription_count() == 0):
        if time.monotonic() > deadline:
            print("agent 1 never subscribed to its observation", file=sys.stderr)
            return 1
        rclpy.spin_once(node, timeout_sec=0.05)

    def head() -> bytes:
        return wire.header(*divmod(time.time_ns(), 1_000_000_000))

    obs_pub.publish(wire.encode_observation(
        head(), key, EPISODE, STEP, AGENT, np.zeros(FOV_LEN, np.uint8), np.array([5, 5]), np.array([9, 5]), -1,
        np.array([PEER]), np.array([OFFSET]), []))
    sent = time.monotonic()
    reply_pub = None
    while not got["action"]:
        if time.monotonic() > deadline:
            print("agent 1 never acted", file=sys.stderr)
            return 1
        rclpy.spin_once(node, timeout_sec=0.02)
        if request_pub is None and time.monotonic() >= sent + float(delay):
            request_pub = node.create_publisher(Request, request_topic(AGENT), WRITER_QOS)
            request_pub.publish(wire.encode_request(head(), key, EPISODE, STEP, PEER, AGENT, False, -OFFSET[0],
                                                    -OFFSET[1], b""))
        asked = [r for r in got["request"] if r.requested]
        if asked and reply_pub is None:
            reply_pub = node.create_publisher(Reply, reply_topic(AGENT), WRITER_QOS)
            vector = wire.f32_bytes(np.zeros(asked[0].message.size, np.float32))
            reply_pub.publish(wire.encode_reply(head(), key, EPISODE, STEP, PEER, AGENT, -OFFSET[0], -OFFSET[1],
                                                vector))
    action = got["action"][0]
    print(f"ACTION timed_out={action.timed_out_ids.tolist()} requested={action.requested_ids.tolist()} "
          f"ms={action.compute_ms:.0f}", flush=True)
    node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))

"""Listens to the protocol topics of a running swarm and prints, as one JSON line, how many observations and
actions it heard and how many carry a valid tag under the swarm key of its environment (and under another key).

    python signed_probe.py NUM_AGENTS MESSAGES TIMEOUT_S
"""

from __future__ import annotations

import json
import sys
import time

import rclpy
from dcc_msgs.msg import Action, Observation

from dcc_ros import wire
from dcc_ros.keys import key_from_env
from dcc_ros.qos import INBOX_QOS
from dcc_ros.topics import action_topic, observation_topic


def main(n: int, wanted: int, timeout_s: float) -> int:
    import os

    key = key_from_env(os.environ)
    other = bytes(16)
    rclpy.init()
    node = rclpy.create_node("signed_probe", namespace="probe")
    counts = {"heard": 0, "valid": 0, "valid_under_other_key": 0, "unsigned": 0}

    def check(decode, data: bytes) -> None:  # noqa: ANN001
        msg = decode(data)
        counts["heard"] += 1
        counts["unsigned"] += not bytes(msg.mac)
        counts["valid"] += key is not None and wire.mac_ok(key, msg.signed, msg.mac)
        counts["valid_under_other_key"] += wire.mac_ok(other, msg.signed, msg.mac)

    for i in range(n):
        node.create_subscription(Observation, observation_topic(i), lambda d: check(wire.decode_observation, d),
                                 INBOX_QOS, raw=True)
        node.create_subscription(Action, action_topic(i), lambda d: check(wire.decode_action, d), INBOX_QOS, raw=True)
    deadline = time.monotonic() + timeout_s
    while counts["heard"] < wanted and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    print(json.dumps(counts), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])))

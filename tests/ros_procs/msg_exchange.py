"""One end of the two-process dcc_msgs exchange test: `send` or `receive` every message type."""

from __future__ import annotations

import sys
import time

import rclpy
from msg_samples import TYPES, differences, sample
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def main(role: str, timeout_s: float = 30.0) -> int:
    rclpy.init()
    node = rclpy.create_node(f"msg_exchange_{role}")
    deadline = time.monotonic() + timeout_s
    if role == "send":
        pubs = {n: node.create_publisher(t, f"/test/{n}", QOS) for n, t in TYPES.items()}
        while any(p.get_subscription_count() == 0 for p in pubs.values()):
            if time.monotonic() > deadline:
                print("send: receiver never matched", file=sys.stderr)
                return 1
            rclpy.spin_once(node, timeout_sec=0.05)
        for n, p in pubs.items():
            p.publish(sample(n))
        # Stay up until the receiver is done (it leaves the graph), so late deliveries still work.
        while any(p.get_subscription_count() > 0 for p in pubs.values()) and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        return 0
    got: dict[str, object] = {}
    for n, t in TYPES.items():
        node.create_subscription(t, f"/test/{n}", lambda m, n=n: got.setdefault(n, m), QOS)
    while len(got) < len(TYPES) and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    status = 0
    for n in TYPES:
        if n not in got:
            print(f"MISSING {n}")
            status = 1
            continue
        diff = differences(sample(n), got[n])
        print(f"{'OK' if not diff else 'DIFF'} {n} {' '.join(diff)}")
        status |= bool(diff)
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))

"""Listen to the simulator's /dcc/map, /dcc/poses and /dcc/goals (latched) and print the first of each as JSON."""

from __future__ import annotations

import json
import sys
import time

import rclpy
from geometry_msgs.msg import PoseArray
from nav_msgs.msg import OccupancyGrid
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def main(out_path: str, timeout_s: float = 300.0) -> int:
    rclpy.init()
    node = rclpy.create_node("map_listener")
    got: dict[str, dict] = {}

    def on_map(msg: OccupancyGrid) -> None:
        got.setdefault("map", {"resolution": msg.info.resolution, "width": msg.info.width,
                               "height": msg.info.height, "origin": [msg.info.origin.position.x,
                                                                      msg.info.origin.position.y],
                               "frame_id": msg.header.frame_id, "data": list(msg.data)})

    def on_poses(name: str, msg: PoseArray) -> None:
        got.setdefault(name, {"xy": [[p.position.x, p.position.y] for p in msg.poses]})

    node.create_subscription(OccupancyGrid, "/dcc/map", on_map, QOS)
    node.create_subscription(PoseArray, "/dcc/poses", lambda m: on_poses("poses", m), QOS)
    node.create_subscription(PoseArray, "/dcc/goals", lambda m: on_poses("goals", m), QOS)
    deadline = time.monotonic() + timeout_s
    while len(got) < 3 and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    with open(out_path, "w") as fh:
        json.dump(got, fh)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0 if len(got) == 3 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))

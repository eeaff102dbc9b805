"""Live memory per protocol channel: what one agent-to-agent writer, and its match on the reader's side, costs.

    .venv/bin/python scripts/channel_memory.py --writers 60 --depths 32 8 --runs 3

One process creates `--writers` `Request` writers (the protocol's QoS, history `depth`) on as many agents' request
topics and publishes `--messages` full requests (256 floats, a MAC) on each; another holds the matching inbox readers,
created before the writers exist. Each reports malloc's in-use bytes (`dcc_ros.heap_stats`) before and after, per
writer: the writer's cost on creation and matching and as its history fills, the reader's per matched writer. Above
32 agents an agent creates such writers when it first needs them, so this is what its memory grows by per new channel.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dcc_ros.transport import LOOPBACK_PROFILE, PROFILES_ENV, RANGE_ENV  # noqa: E402


def measure(role: str, writers: int, depth: int, messages: int) -> dict:
    """In a child process: one side of the channels, its in-use KiB per writer at each stage."""
    import rclpy
    from dcc_msgs.msg import Request
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile

    from dcc_ros.heap_stats import malloc_info
    from dcc_ros.qos import INBOX_QOS, WRITER_QOS

    mallinfo = malloc_info()
    if mallinfo is None:
        raise SystemExit("channel_memory: needs glibc's malloc or jemalloc")

    def kib() -> float:
        return mallinfo().in_use / 1024

    rclpy.init()
    node = rclpy.create_node(f"channel_memory_{role}")
    executor = SingleThreadedExecutor()
    executor.add_node(node)

    def spin(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)

    topics = [f"/agent_{k}/dcc/request" for k in range(writers)]
    if role == "writers":
        qos = QoSProfile(history=WRITER_QOS.history, depth=depth, reliability=WRITER_QOS.reliability,
                         durability=WRITER_QOS.durability)
        spin(1.0)
        start = kib()
        pubs = [node.create_publisher(Request, t, qos) for t in topics]
        while sum(p.get_subscription_count() for p in pubs) < writers:
            spin(0.2)
        spin(2.0)
        matched = kib()
        msg = Request(requested=True, message=[0.5] * 256, mac=list(range(16)))
        for step in range(messages):
            msg.step = step
            for p in pubs:
                p.publish(msg)
            spin(0.05)
        spin(3.0)
        result = {"create_and_match": (matched - start) / writers, "fill": (kib() - matched) / writers}
        spin(3.0)  # the readers take the last samples
    else:
        received = [0]
        subs = [node.create_subscription(Request, t, lambda _m: received.__setitem__(0, received[0] + 1), INBOX_QOS)
                for t in topics]
        spin(3.0)
        start = kib()
        while sum(s.get_publisher_count() for s in subs) < writers:
            spin(0.2)
        spin(2.0)
        matched = kib()
        while received[0] < writers * messages:
            spin(0.2)
        spin(1.0)
        result = {"match": (matched - start) / writers, "receive": (kib() - matched) / writers}
    rclpy.shutdown()
    return result


def run_pair(writers: int, depth: int, messages: int, domain: int) -> dict:
    env = {**os.environ, "ROS_DOMAIN_ID": str(domain), "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
           PROFILES_ENV: str(LOOPBACK_PROFILE), RANGE_ENV: "SUBNET"}
    env.pop("ROS_DISCOVERY_SERVER", None)
    argv = [sys.executable, __file__, "--role"]
    common = ["--writers", str(writers), "--depths", str(depth), "--messages", str(messages)]
    readers = subprocess.Popen([*argv, "readers", *common], stdout=subprocess.PIPE, text=True, env=env)
    time.sleep(5.0)  # the readers exist (and are measured from) before any writer
    done = subprocess.run([*argv, "writers", *common], capture_output=True, text=True, env=env, timeout=300)
    out, _ = readers.communicate(timeout=300)
    if done.returncode or readers.returncode:
        raise SystemExit(f"channel_memory: a side failed: {done.stderr.strip()[-300:]}")
    return {**json.loads(done.stdout.strip().splitlines()[-1]), **json.loads(out.strip().splitlines()[-1])}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--writers", type=int, default=60)
    ap.add_argument("--depths", type=int, nargs="+", default=[32, 8], help="writer history depths to compare")
    ap.add_argument("--messages", type=int, default=40, help="requests published on each writer")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--domain", type=int, default=93)
    ap.add_argument("--role", choices=["writers", "readers"], help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.writers < 1 or args.messages < 1 or args.runs < 1 or min(args.depths) < 1:
        ap.error("--writers, --messages, --runs and every depth must be at least 1")
    if args.role:
        print(json.dumps(measure(args.role, args.writers, args.depths[0], args.messages)))
        return 0
    print(f"{'depth':>5s} {'writer: create+match':>21s} {'fill':>6s} {'total':>6s} {'reader: match':>14s} "
          f"{'receive':>8s}   KiB per writer, median of {args.runs}")
    for depth in args.depths:
        rows = [run_pair(args.writers, depth, args.messages, args.domain) for _ in range(args.runs)]
        med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
        print(f"{depth:5d} {med['create_and_match']:21.1f} {med['fill']:6.1f} "
              f"{med['create_and_match'] + med['fill']:6.1f} {med['match']:14.1f} {med['receive']:8.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

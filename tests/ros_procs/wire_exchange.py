"""Ends of the wire tests: `send` publishes dcc_ros.wire bytes, `receive` takes them typed and raw,
`junk ID` sends truncated and garbage buffers to agent ID's topics."""

from __future__ import annotations

import sys
import time

import numpy as np
import rclpy
from dcc_msgs.msg import Action, Observation, Reply, Request
from msg_samples import differences, sample

from dcc_ros import wire
from dcc_ros.bench.rclpy_codec import sign, signed_fields, verify
from dcc_ros.qos import WRITER_QOS
from dcc_ros.topics import observation_topic, reply_topic, request_topic

KEY = bytes(range(16, 48))
TYPES = {"Observation": Observation, "Request": Request, "Reply": Reply, "Action": Action}
DECODE = {"Observation": wire.decode_observation, "Request": wire.decode_request, "Reply": wire.decode_reply,
          "Action": wire.decode_action}


def expected(name: str) -> object:
    """The sample as the wire encoder sends it: empty frame_id, signed under KEY."""
    msg = sample(name)
    msg.header.frame_id = ""
    sign(KEY, name.lower(), msg)
    return msg


def encoded(name: str) -> bytes:
    m = sample(name)
    head = wire.header(m.header.stamp.sec, m.header.stamp.nanosec)
    if name == "Request":
        return wire.encode_request(head, KEY, m.episode_id, m.step, m.sender_id, m.receiver_id, m.requested, m.dx,
                                   m.dy, wire.f32_bytes(np.asarray(m.message)))
    if name == "Reply":
        return wire.encode_reply(head, KEY, m.episode_id, m.step, m.sender_id, m.receiver_id, m.dx, m.dy,
                                 wire.f32_bytes(np.asarray(m.message)))
    if name == "Action":
        return wire.encode_action(head, KEY, m.episode_id, m.step, m.agent_id, m.action,
                                  wire.f32_bytes(np.asarray(m.q_values)), list(m.requested_ids),
                                  list(m.timed_out_ids), m.compute_ms)
    offsets = np.stack([np.asarray(m.neighbor_dx), np.asarray(m.neighbor_dy)], axis=1)
    return wire.encode_observation(head, KEY, m.episode_id, m.step, m.agent_id, np.asarray(m.fov),
                                   (m.cell_x, m.cell_y), (m.goal_x, m.goal_y), m.previous_action,
                                   np.asarray(m.neighbor_ids), offsets, list(m.lost_ids))


def wait_matched(node: rclpy.node.Node, pubs: list, deadline: float) -> bool:
    while any(p.get_subscription_count() == 0 for p in pubs):
        if time.monotonic() > deadline:
            return False
        rclpy.spin_once(node, timeout_sec=0.05)
    return True


def main(role: str, arg: str = "", timeout_s: float = 60.0) -> int:
    rclpy.init()
    node = rclpy.create_node(f"wire_{role}")
    deadline = time.monotonic() + timeout_s
    if role in ("send", "junk"):
        if role == "send":
            pubs = {n: node.create_publisher(t, f"/test/wire/{n}", WRITER_QOS) for n, t in TYPES.items()}
            payloads = {n: [encoded(n)] for n in TYPES}
        else:
            agent = int(arg)
            pubs = {"Observation": node.create_publisher(Observation, observation_topic(agent), WRITER_QOS),
                    "Request": node.create_publisher(Request, request_topic(agent), WRITER_QOS),
                    "Reply": node.create_publisher(Reply, reply_topic(agent), WRITER_QOS)}
            rng = np.random.default_rng(1)
            # No empty buffer: Fast DDS never delivers a 0-byte sample, and a reliable writer stalls behind it.
            payloads = {n: [wire.ENCAPSULATION, encoded(n)[:37], encoded(n)[:-5],
                            wire.ENCAPSULATION + rng.integers(0, 256, 300, dtype=np.uint8).tobytes()]
                        for n in pubs}
        if not wait_matched(node, list(pubs.values()), deadline):
            print(f"{role}: never matched", file=sys.stderr)
            return 1
        for n, pub in pubs.items():
            for data in payloads[n]:
                pub.publish(data)
        end = time.monotonic() + 2.0  # let reliable delivery finish
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        return 0
    typed: dict[str, object] = {}
    raw: dict[str, bytes] = {}
    for n, t in TYPES.items():
        node.create_subscription(t, f"/test/wire/{n}", lambda m, n=n: typed.setdefault(n, m), WRITER_QOS)
        node.create_subscription(t, f"/test/wire/{n}", lambda d, n=n: raw.setdefault(n, d), WRITER_QOS, raw=True)
    while (len(typed) < len(TYPES) or len(raw) < len(TYPES)) and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    ok_typed = ok_raw = 0
    for n in TYPES:
        want = expected(n)
        if n in typed:
            diff = differences(want, typed[n])
            good = not diff and verify(KEY, n.lower(), typed[n])
            ok_typed += good
            print(f"{'typed ok' if good else 'typed DIFF'} {n} {diff}")
        if n in raw:
            d = DECODE[n](raw[n])
            good = d.signed == signed_fields(n.lower(), want) and wire.mac_ok(KEY, d.signed, d.mac)
            ok_raw += good
            print(f"{'raw ok' if good else 'raw DIFF'} {n}")
    print(f"OK typed {ok_typed}")
    print(f"OK raw {ok_raw}")
    return 0 if ok_typed == ok_raw == len(TYPES) else 1


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))

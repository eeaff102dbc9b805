#!/usr/bin/env python
"""Micro-benchmark: one agent-step's message work through rclpy's Python messages against dcc_ros.wire.

An agent-step with K FOV neighbours, all requested: take its Observation, send K Requests, take K
Requests, send K Replies, take K Replies, send one Action, every message signed and verified. The rclpy
side is what a typed subscription and publisher do around the C serializer (`deserialize_message`,
`serialize_message` stand in for take and publish, the same conversions); DDS itself is left out of both.

    .venv/bin/python scripts/bench_wire.py --neighbours 0 2 4 --runs 7
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np
from dcc_msgs.msg import Action, Observation, Reply, Request
from rclpy.serialization import deserialize_message, serialize_message

from dcc_ros import wire
from dcc_ros.bench.rclpy_codec import decode_observation, encode_observation, float_array, sign, vector_of, verify

KEY = bytes(range(32))


def inputs(k: int) -> dict:
    rng = np.random.default_rng(0)
    return dict(fov=(rng.random((6, 9, 9)) < 0.3).astype(np.float32), cell=np.array([5, 6]), goal=np.array([30, 2]),
                ids=np.arange(k) * 2 + 1, offsets=np.array([[1, -i] for i in range(k)]).reshape(-1, 2),
                e=rng.standard_normal(256).astype(np.float32), q=rng.standard_normal(5).astype(np.float32))


def step_rclpy(x: dict, obs_cdr: bytes) -> None:
    msg = deserialize_message(obs_cdr, Observation)
    assert verify(KEY, "observation", msg)
    obs = decode_observation(msg)
    vec = float_array(x["e"])
    out = []
    for j, (dx, dy) in zip(obs.neighbor_ids.tolist(), obs.neighbor_offsets.tolist(), strict=True):
        req = Request(episode_id=1, step=2, sender_id=0, receiver_id=j, requested=True, dx=dx, dy=dy)
        req.message = vec
        sign(KEY, "request", req)
        out.append(serialize_message(req))
    for data in out:
        msg = deserialize_message(data, Request)
        assert verify(KEY, "request", msg)
        vector_of(msg.message)
    out = []
    for j in obs.neighbor_ids.tolist():
        rep = Reply(episode_id=1, step=2, sender_id=0, receiver_id=j, dx=1, dy=0)
        rep.message = vec
        sign(KEY, "reply", rep)
        out.append(serialize_message(rep))
    for data in out:
        msg = deserialize_message(data, Reply)
        assert verify(KEY, "reply", msg)
        vector_of(msg.message)
    act = Action(episode_id=1, step=2, agent_id=0, action=3, compute_ms=1.0)
    act.q_values = float_array(x["q"])
    act.requested_ids = obs.neighbor_ids.tolist()
    act.timed_out_ids = []
    sign(KEY, "action", act)
    serialize_message(act)


def step_wire(x: dict, obs_cdr: bytes) -> None:
    raw = wire.decode_observation(obs_cdr)
    assert wire.mac_ok(KEY, raw.signed, raw.mac)
    obs = raw.observation()
    head = wire.header(1, 2)
    vec = wire.f32_bytes(x["e"])
    out = [wire.encode_request(head, KEY, 1, 2, 0, j, True, dx, dy, vec)
           for j, (dx, dy) in zip(obs.neighbor_ids.tolist(), obs.neighbor_offsets.tolist(), strict=True)]
    for data in out:
        msg = wire.decode_request(data)
        assert wire.mac_ok(KEY, msg.signed, msg.mac)
    out = [wire.encode_reply(head, KEY, 1, 2, 0, j, 1, 0, vec) for j in obs.neighbor_ids.tolist()]
    for data in out:
        msg = wire.decode_reply(data)
        assert wire.mac_ok(KEY, msg.signed, msg.mac)
    wire.encode_action(head, KEY, 1, 2, 0, 3, wire.f32_bytes(x["q"]), obs.neighbor_ids.tolist(), [], 1.0)


def time_us(fn, x: dict, obs_cdr: bytes, loops: int) -> float:  # noqa: ANN001
    t0 = time.process_time()
    for _ in range(loops):
        fn(x, obs_cdr)
    return (time.process_time() - t0) / loops * 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--neighbours", type=int, nargs="+", default=[0, 2, 4])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--loops", type=int, default=2000)
    args = ap.parse_args()
    print("| FOV neighbours | rclpy messages: us / agent-step | wire: us / agent-step | ratio |")
    print("|---|---|---|---|")
    for k in args.neighbours:
        x = inputs(k)
        msg = encode_observation(1, 2, 0, x["fov"], x["cell"], x["goal"], 3, x["ids"], x["offsets"], [])
        sign(KEY, "observation", msg)
        obs_cdr = serialize_message(msg)
        a = statistics.median(time_us(step_rclpy, x, obs_cdr, args.loops) for _ in range(args.runs))
        b = statistics.median(time_us(step_wire, x, obs_cdr, args.loops) for _ in range(args.runs))
        print(f"| {k} | {a:.0f} | {b:.0f} | {a / b:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

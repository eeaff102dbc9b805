"""dcc_ros.wire against rclpy's own serializer: the same bytes, the same fields, the same HMAC."""

from __future__ import annotations

import array
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from dcc_msgs.msg import Action, Observation, Reply, Request, ShieldMessage
from rclpy.serialization import deserialize_message, serialize_message

from dcc_core.planning.distributed_shield import Commit, Intent, Kind, ShieldView, decode_payload, encode_payload
from dcc_ros import wire
from dcc_ros.auth import MAC_SIZE
from dcc_ros.bench.rclpy_codec import decode_observation as decode_observation_msg
from dcc_ros.bench.rclpy_codec import encode_observation as encode_observation_msg
from dcc_ros.bench.rclpy_codec import sign, signed_fields, verify

KEY = bytes(range(32))
PROCS = Path(__file__).parent / "ros_procs"
_ALIGN = {"int8": 1, "uint8": 1, "boolean": 1, "octet": 1, "char": 1, "int16": 2, "uint16": 2, "int32": 4,
          "uint32": 4, "float": 4}


def padding(msg: object) -> set[int]:
    """Buffer offsets of the CDR alignment padding of `msg`, walked from rclpy's own field table."""
    pad: set[int] = set()
    pos = 0  # relative to the payload, after the 4-byte encapsulation

    def align(n: int) -> None:
        nonlocal pos
        while pos % n:
            pad.add(4 + pos)
            pos += 1

    def walk(m: object) -> None:
        nonlocal pos
        for name, kind in m.get_fields_and_field_types().items():
            value = getattr(m, name)
            if "/" in kind:
                walk(value)
            elif kind == "string":
                align(4)
                pos += 4 + len(value.encode()) + 1
            elif kind.startswith("sequence<"):
                item = _ALIGN[kind[9:-1]]
                align(4)
                pos += 4
                if len(value):
                    align(item)
                pos += item * len(value)
            else:
                align(_ALIGN[kind])
                pos += _ALIGN[kind]

    walk(msg)
    return pad


def assert_same_cdr(ours: bytes, msg: object) -> None:
    """Byte for byte as rclpy writes `msg`, except the alignment padding (Fast-CDR leaves it uninitialised)."""
    theirs = serialize_message(msg)
    assert len(ours) == len(theirs)
    pad = padding(msg)
    diff = [i for i in range(len(ours)) if ours[i] != theirs[i] and i not in pad]
    assert diff == [], f"differ at {diff[:8]}"
    assert all(ours[i] == 0 for i in pad if i < len(ours))


def fill_header(msg: object, sec: int, nanosec: int) -> None:
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec


RNG = np.random.default_rng(7)
VEC = RNG.standard_normal(256).astype(np.float32)


def requests() -> list[Request]:
    out = []
    for requested, vec, key in ((True, VEC, None), (False, VEC[:0], None), (True, VEC, KEY), (False, VEC[:0], KEY)):
        m = Request(episode_id=2**31 + 5, step=77, sender_id=3, receiver_id=65535, requested=requested, dx=-4, dy=3)
        fill_header(m, 1700000000, 999999999)
        m.message = array.array("f", vec.tobytes())
        sign(key, "request", m)
        out.append(m)
    return out


def replies() -> list[Reply]:
    out = []
    for vec, key in ((VEC, None), (VEC, KEY), (VEC[:3], KEY)):
        m = Reply(episode_id=12, step=0, sender_id=9, receiver_id=1, dx=4, dy=-1)
        fill_header(m, -3, 5)
        m.message = array.array("f", vec.tobytes())
        sign(key, "reply", m)
        out.append(m)
    return out


def actions() -> list[Action]:
    out = []
    for k, (req, tout, key) in enumerate((([], [], None), ([2], [], KEY), ([1, 4, 9], [4], KEY),
                                          ([1, 2], [1, 2, 3], None))):
        m = Action(episode_id=99, step=255, agent_id=31, action=3, compute_ms=1.25)
        if k % 2:  # the distributed shield's fields
            m.proposed_action, m.shield_messages, m.shield_bytes, m.shield_rounds = 1, 70000 + k, 2**31 + k, 9
        fill_header(m, 17, 18)
        m.q_values = array.array("f", VEC[:5].tobytes())
        m.requested_ids, m.timed_out_ids = req, tout
        sign(key, "action", m)
        out.append(m)
    return out


def shield_messages() -> list[ShieldMessage]:
    view = ShieldView(3, (5, 6), 2.5, ((4, 6), (5, 6)), (1, 7))
    out = []
    for kind, payload, key in ((Kind.ANNOUNCE, (view,), KEY), (Kind.INTENT, Intent((5, 7)), None),
                               (Kind.COMMIT, Commit((5, 7), 3), KEY), (Kind.COMMIT, Commit(None), None)):
        m = ShieldMessage(episode_id=41, step=8, sender_id=3, receiver_id=1, kind=int(kind), round=2)
        fill_header(m, 4, 5)
        m.data = array.array("B", encode_payload(payload))
        sign(key, "shield", m)
        out.append(m)
    return out


def observations() -> list[tuple[Observation, dict]]:
    out = []
    fov = (RNG.random((6, 9, 9)) < 0.4).astype(np.float32)
    for k, lost, key in ((0, [], None), (1, [5], KEY), (3, [], KEY), (4, [0, 7, 60], None)):
        args = dict(episode_id=7, step=3, agent_id=2, fov=fov, cell=np.array([17, 3]), goal=np.array([39, 0]),
                    previous_action=-1 if k == 0 else 2, neighbor_ids=np.arange(k) * 3 + 1,
                    neighbor_offsets=np.array([[i - 2, 4 - i] for i in range(k)]).reshape(-1, 2), lost_ids=lost)
        m = encode_observation_msg(**args)
        fill_header(m, 1, 2)
        sign(key, "observation", m)
        out.append((m, dict(args, key=key)))
    return out


def test_encoders_write_the_bytes_rclpy_writes() -> None:
    for m in requests():
        key = KEY if len(m.mac) else None
        ours = wire.encode_request(wire.header(m.header.stamp.sec, m.header.stamp.nanosec), key, m.episode_id,
                                   m.step, m.sender_id, m.receiver_id, m.requested, m.dx, m.dy,
                                   wire.f32_bytes(np.asarray(m.message)))
        assert_same_cdr(ours, m)
    for m in replies():
        key = KEY if len(m.mac) else None
        ours = wire.encode_reply(wire.header(-3, 5), key, m.episode_id, m.step, m.sender_id, m.receiver_id, m.dx,
                                 m.dy, wire.f32_bytes(np.asarray(m.message)))
        assert_same_cdr(ours, m)
    for m in actions():
        key = KEY if len(m.mac) else None
        ours = wire.encode_action(wire.header(17, 18), key, m.episode_id, m.step, m.agent_id, m.action,
                                  wire.f32_bytes(np.asarray(m.q_values)), list(m.requested_ids),
                                  list(m.timed_out_ids), m.compute_ms, m.proposed_action, m.shield_messages,
                                  m.shield_bytes, m.shield_rounds)
        assert_same_cdr(ours, m)
    for m in shield_messages():
        key = KEY if len(m.mac) else None
        ours = wire.encode_shield(wire.header(4, 5), key, m.episode_id, m.step, m.sender_id, m.receiver_id, m.kind,
                                  m.round, bytes(m.data))
        assert_same_cdr(ours, m)
    for m, args in observations():
        ours = wire.encode_observation(wire.header(1, 2), args["key"], args["episode_id"], args["step"],
                                       args["agent_id"], args["fov"], args["cell"], args["goal"],
                                       args["previous_action"], args["neighbor_ids"], args["neighbor_offsets"],
                                       sorted(args["lost_ids"]))
        assert_same_cdr(ours, m)
        assert deserialize_message(ours, Observation) == m


def test_decoders_read_what_rclpy_writes_and_cover_the_signed_fields() -> None:
    for m in requests():
        m.header.frame_id = "map/a"  # a non-empty string shifts every later field
        d = wire.decode_request(serialize_message(m))
        assert (d.episode_id, d.step, d.sender_id, d.receiver_id, d.requested, d.dx, d.dy) == (
            m.episode_id, m.step, m.sender_id, m.receiver_id, m.requested, m.dx, m.dy)
        assert d.message.tobytes() == np.asarray(m.message, np.float32).tobytes()
        assert d.signed == signed_fields("request", m) and d.mac == bytes(m.mac)
        assert wire.mac_ok(KEY if len(m.mac) else None, d.signed, d.mac)
    for m in replies():
        m.header.frame_id = "xy"
        d = wire.decode_reply(serialize_message(m))
        assert (d.episode_id, d.step, d.sender_id, d.receiver_id, d.dx, d.dy) == (
            m.episode_id, m.step, m.sender_id, m.receiver_id, m.dx, m.dy)
        assert d.message.tobytes() == np.asarray(m.message, np.float32).tobytes()
        assert d.signed == signed_fields("reply", m) and d.mac == bytes(m.mac)
    for m in actions():
        m.header.frame_id = "map"
        d = wire.decode_action(serialize_message(m))
        assert (d.episode_id, d.step, d.agent_id, d.action, d.compute_ms) == (
            m.episode_id, m.step, m.agent_id, m.action, m.compute_ms)
        assert d.q_values.tobytes() == np.asarray(m.q_values, np.float32).tobytes()
        assert d.requested_ids.tolist() == list(m.requested_ids)
        assert d.timed_out_ids.tolist() == list(m.timed_out_ids)
        assert (d.proposed_action, d.shield_messages, d.shield_bytes, d.shield_rounds) == (
            m.proposed_action, m.shield_messages, m.shield_bytes, m.shield_rounds)
        assert d.signed == signed_fields("action", m) and d.mac == bytes(m.mac)
    for m in shield_messages():
        m.header.frame_id = "abc"
        d = wire.decode_shield(serialize_message(m))
        assert (d.episode_id, d.step, d.sender_id, d.receiver_id, d.kind, d.round, d.data) == (
            m.episode_id, m.step, m.sender_id, m.receiver_id, m.kind, m.round, bytes(m.data))
        assert d.signed == signed_fields("shield", m) and d.mac == bytes(m.mac)
        assert wire.mac_ok(KEY if len(m.mac) else None, d.signed, d.mac)
        assert decode_payload(d.kind, d.data) is not None
    for m, _ in observations():
        m.header.frame_id = "a"
        d = wire.decode_observation(serialize_message(m))
        assert d.signed == signed_fields("observation", m) and d.mac == bytes(m.mac)
        ours, theirs = d.observation(), decode_observation_msg(m)
        for name in ("episode_id", "step", "agent_id", "cell", "goal", "previous_action", "lost_ids"):
            assert getattr(ours, name) == getattr(theirs, name)
        for name in ("fov", "neighbor_ids", "neighbor_offsets"):
            a, b = getattr(ours, name), getattr(theirs, name)
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)


def test_a_signed_message_verifies_whichever_side_decodes_it() -> None:
    head = wire.header(5, 6)
    data = wire.encode_request(head, KEY, 1, 2, 3, 4, True, 1, -1, VEC.tobytes())
    msg = deserialize_message(data, Request)
    assert len(msg.mac) == MAC_SIZE and verify(KEY, "request", msg)
    assert not verify(bytes(32), "request", msg)
    d = wire.decode_request(data)
    assert wire.mac_ok(KEY, d.signed, d.mac) and not wire.mac_ok(bytes(32), d.signed, d.mac)
    tampered = bytearray(data)
    tampered[60] ^= 1  # inside the vector
    d = wire.decode_request(bytes(tampered))
    assert not wire.mac_ok(KEY, d.signed, d.mac)
    assert not verify(KEY, "request", deserialize_message(bytes(tampered), Request))
    d = wire.decode_request(wire.encode_request(head, None, 1, 2, 3, 4, True, 1, -1, VEC.tobytes()))
    assert d.mac == b"" and not wire.mac_ok(KEY, d.signed, d.mac) and wire.mac_ok(None, d.signed, d.mac)


DECODERS = {Request: wire.decode_request, Reply: wire.decode_reply, Action: wire.decode_action,
            Observation: wire.decode_observation}
KIND = {Request: "request", Reply: "reply", Action: "action", Observation: "observation"}


def _rclpy_decodes(data: bytes, msg_type: type) -> bool:
    try:
        deserialize_message(data, msg_type)
    except Exception:  # noqa: BLE001 - rclpy raises a bare RuntimeError-like error per failure
        return False
    return True


def _ours_decodes(data: bytes, msg_type: type) -> bool:
    try:
        DECODERS[msg_type](data)
    except wire.WireError:
        return False
    return True


def test_malformed_buffers_are_refused_where_rclpy_refuses_them() -> None:
    samples = [requests()[2], replies()[1], actions()[2], observations()[1][0]]
    rng = np.random.default_rng(3)
    for m in samples:
        t = type(m)
        good = serialize_message(m)
        for cut in range(len(good)):  # every truncation
            short = good[:cut]
            assert not _ours_decodes(short, t) or _rclpy_decodes(short, t), (t.__name__, cut)
        for _ in range(300):  # random corruptions of one byte
            bad = bytearray(good)
            bad[int(rng.integers(len(bad)))] = int(rng.integers(256))
            bad = bytes(bad)
            ours, theirs = _ours_decodes(bad, t), _rclpy_decodes(bad, t)
            assert not ours or theirs, (t.__name__, bad.hex())
            if ours:  # the same fields as rclpy reads
                assert DECODERS[t](bad).signed == signed_fields(KIND[t], deserialize_message(bad, t))
            elif theirs:  # stricter than rclpy only on a frame_id without its NUL, or a bool neither 0 nor 1
                assert _stricter_than_rclpy(bad, t), bad.hex()
    assert not _ours_decodes(b"", Request) and not _ours_decodes(b"\x00\x01\x00\x00" + b"\xff" * 40, Reply)
    be = b"\x00\x00" + serialize_message(requests()[0])[2:]  # big-endian encapsulation: not from this platform
    assert not _ours_decodes(be, Request)


def _stricter_than_rclpy(data: bytes, msg_type: type) -> bool:
    (n,) = wire._U32.unpack_from(data, 12)
    if 1 <= n <= len(data) - 16 and data[15 + n] != 0:
        return True
    return msg_type is Request and data[wire._body(data) + 12] > 1


def test_decoded_observation_refuses_what_codec_refuses() -> None:
    m, _ = observations()[2]
    for field, value, text in (("fov", [2] * 486, "0/1"), ("fov", [0] * 485, "485 values"),
                               ("neighbor_dx", [1, 2], "lengths differ"), ("neighbor_dx", [9, 0, 0], "outside"),
                               ("neighbor_ids", [1, 1, 5], "ascending"), ("previous_action", 7, "out of range")):
        bad = deserialize_message(serialize_message(m), Observation)
        setattr(bad, field, value)
        with pytest.raises(ValueError, match=text):
            decode_observation_msg(bad)
        with pytest.raises(ValueError, match=text):
            wire.decode_observation(serialize_message(bad)).observation()


def _wait_for(proc: subprocess.Popen, pattern: str, timeout_s: float, lines: list[str]) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            return False
        lines.append(line)
        if re.search(pattern, line):
            return True
    return False


@pytest.mark.ros
def test_raw_bytes_cross_processes_and_junk_never_crashes_an_agent(venv_python: str, ros_env: dict[str, str]) -> None:
    """Wire-encoded bytes arrive as the same messages in another process (typed and raw subscriptions), and a
    real agent process takes truncated and garbage buffers on its topics, counts them and stays up."""
    env = dict(ros_env, PYTHONPATH=str(PROCS))
    receiver = subprocess.Popen([venv_python, str(PROCS / "wire_exchange.py"), "receive"], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    sender = subprocess.run([venv_python, str(PROCS / "wire_exchange.py"), "send"], env=env, capture_output=True,
                            text=True, timeout=120)
    out = receiver.communicate(timeout=120)[0]
    assert sender.returncode == 0, sender.stdout + sender.stderr
    assert receiver.returncode == 0 and "OK typed 4" in out and "OK raw 4" in out, out
    agent = subprocess.Popen([venv_python, "-m", "dcc_ros.agent_node", "--ros-args", "-p", "agent_ids:=1",
                              "-p", f"policy:={Path(__file__).parents[1] / 'models' / 'dcc_policy.pt'}",
                              "-p", "num_agents:=4", "-p", "precreate_publishers:=false"],
                             env=ros_env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    lines: list[str] = []
    try:
        assert _wait_for(agent, r"agents \[1\] ready", 120, lines), "".join(lines)
        junk = subprocess.run([venv_python, str(PROCS / "wire_exchange.py"), "junk", "1"], env=env,
                              capture_output=True, text=True, timeout=120)
        assert junk.returncode == 0, junk.stdout + junk.stderr
        assert agent.poll() is None, "".join(lines)
    finally:
        agent.send_signal(signal.SIGINT)
        rest = agent.communicate(timeout=60)[1]
    text = "".join(lines) + rest
    for kind in ("malformed-observation", "malformed-request", "malformed-reply"):
        assert f"dropping {kind} message" in text, text
    counts = re.search(r"dropped (\{.*\})", text)
    assert counts is not None, text
    assert agent.returncode == 0, text


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))


def test_no_node_imports_the_benchmark_tools() -> None:
    """`wire` is the nodes' one codec: the rclpy-object codec and the messaging floor (`dcc_ros.bench`) stay out of
    every production module."""
    import ast

    package = Path(wire.__file__).parent
    offenders = []
    for path in package.rglob("*.py"):
        if package / "bench" in path.parents:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [("." * node.level) + (node.module or "")] if isinstance(node, ast.ImportFrom) else [])
            offenders += [(path.name, n) for n in names if n.startswith(("dcc_ros.bench", ".bench"))]
    assert not offenders

"""Two OS processes, each a real rclpy node over Fast DDS, exchange every dcc_msgs type."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from .ros_procs import msg_samples  # noqa: F401  (fails early if dcc_msgs is not importable)

PROCS = Path(__file__).parent / "ros_procs"
pytestmark = pytest.mark.ros


def test_every_message_type_crosses_two_processes(venv_python: str, ros_env: dict[str, str]) -> None:
    env = dict(ros_env, PYTHONPATH=str(PROCS))
    receiver = subprocess.Popen([venv_python, str(PROCS / "msg_exchange.py"), "receive"], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    sender = subprocess.Popen([venv_python, str(PROCS / "msg_exchange.py"), "send"], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out, _ = receiver.communicate(timeout=60)
    sender_out, _ = sender.communicate(timeout=60)
    assert sender.returncode == 0, sender_out
    lines = [ln for ln in out.splitlines() if ln.split(" ")[0] in ("OK", "DIFF", "MISSING")]
    assert sorted(ln.split()[1] for ln in lines) == sorted(msg_samples.TYPES), out
    assert all(ln.startswith("OK") for ln in lines), out
    assert receiver.returncode == 0, out


def test_sample_comparison_detects_a_changed_field() -> None:
    a, b = msg_samples.sample("Request"), msg_samples.sample("Request")
    b.message[17] += 1.0
    b.header.stamp.nanosec += 1
    assert msg_samples.differences(a, b) == ["header.stamp.nanosec", "message"]

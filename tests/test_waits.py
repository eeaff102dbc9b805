"""Bounded waits count from a connected channel: a neighbour whose publisher to an agent has not matched yet
(created when first needed, discovery still running) is waited for up to the connect bound, not timed out."""

from __future__ import annotations

import re
import signal
import subprocess
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros
PROCS = Path(__file__).parent / "ros_procs"
POLICY = Path(__file__).parents[1] / "models" / "dcc_policy.pt"


@pytest.mark.parametrize(("connect_timeout", "timed_out"), [("6.0", "[]"), ("0.0", "[2]")])
def test_a_wait_goes_on_for_a_neighbour_not_yet_connected(connect_timeout: str, timed_out: str, venv_python: str,
                                                          ros_env: dict[str, str]) -> None:
    env = dict(ros_env, DCC_SWARM_KEY="3c" * 16, PYTHONPATH=str(PROCS))
    agent = subprocess.Popen([venv_python, "-m", "dcc_ros.agent_node", "--ros-args", "-p", "agent_ids:=1",
                              "-p", f"policy:={POLICY}", "-p", "num_agents:=4", "-p", "precreate_publishers:=false",
                              "-p", "request_timeout_s:=0.3", "-p", "reply_timeout_s:=0.3",
                              "-p", f"connect_timeout_s:={connect_timeout}"],
                             env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    try:
        # The peer's publisher to agent 1 appears 1.5 s after the observation: five bounded waits later.
        peer = subprocess.run([venv_python, str(PROCS / "late_peer.py"), "1.5"], env=env, capture_output=True,
                              text=True, timeout=120)
    finally:
        time.sleep(0.2)
        agent.send_signal(signal.SIGINT)
        log = agent.communicate(timeout=60)[1]
    assert peer.returncode == 0, peer.stdout + peer.stderr + log
    action = re.search(r"ACTION timed_out=(\[.*?\])", peer.stdout)
    assert action is not None, peer.stdout
    assert action.group(1) == timed_out, peer.stdout + log
    if timed_out == "[]":
        assert "waits went on for a neighbour not yet connected" in log, log

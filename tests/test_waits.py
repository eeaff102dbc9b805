"""Bounded waits count from a proven channel: a neighbour never heard from, whose publisher to an agent is
created when first needed (discovery may still be running), is waited for up to the connect bound, not timed
out; with publishers created ahead (the start barrier proves every channel) a silent neighbour times out at the
bound."""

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


@pytest.mark.parametrize(("connect_timeout", "peer", "precreate", "timed_out"),
                         [("6.0", "1.5", "false", "[]"), ("0.0", "1.5", "false", "[2]"),
                          ("6.0", "silent", "true", "[2]")])
def test_a_wait_goes_on_for_a_neighbour_not_yet_connected(connect_timeout: str, peer: str, precreate: str,
                                                          timed_out: str, venv_python: str,
                                                          ros_env: dict[str, str]) -> None:
    env = dict(ros_env, DCC_SWARM_KEY="3c" * 16, PYTHONPATH=str(PROCS))
    agent = subprocess.Popen([venv_python, "-m", "dcc_ros.agent_node", "--ros-args", "-p", "agent_ids:=1",
                              "-p", f"policy:={POLICY}", "-p", "num_agents:=4",
                              "-p", f"precreate_publishers:={precreate}",
                              "-p", "request_timeout_s:=0.3", "-p", "reply_timeout_s:=0.3",
                              "-p", f"connect_timeout_s:={connect_timeout}"],
                             env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    try:
        # "1.5": the peer's publisher to agent 1 appears 1.5 s after the observation, five bounded waits later;
        # "silent": it is matched from the start and never sends.
        done = subprocess.run([venv_python, str(PROCS / "late_peer.py"), peer], env=env, capture_output=True,
                              text=True, timeout=120)
    finally:
        time.sleep(0.2)
        agent.send_signal(signal.SIGINT)
        log = agent.communicate(timeout=60)[1]
    assert done.returncode == 0, done.stdout + done.stderr + log
    action = re.search(r"ACTION timed_out=(\[.*?\]) requested=\[.*?\] ms=(\d+)", done.stdout)
    assert action is not None, done.stdout
    assert action.group(1) == timed_out, done.stdout + log
    if peer == "silent":  # proven, so the 0.3 s bound holds (two rounds at most), not the 6 s connect bound
        assert int(action.group(2)) < 2000, done.stdout + log
    if timed_out == "[]":
        assert "waits went on for a neighbour not yet connected" in log, log

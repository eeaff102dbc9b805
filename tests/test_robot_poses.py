"""Robots that report their pose as localization does (PoseWithCovarianceStamped on `amcl_pose`).

The simulator, the agents and simulated robots run as single nodes, each its own OS process over real DDS, with
the parameters a user sets for nav2's AMCL; the episode must equal the in-process rollout on grid positions.
"""

from __future__ import annotations

import signal
import subprocess
from pathlib import Path

import pytest

from dcc_core.data.trace import read_trace

from .conftest import BIN, make_test_set, run_eval_trace

pytestmark = pytest.mark.ros
STEPS = 8
# Robot 0 reports its pose in the odometry frame, five times a second.
ODOM_PUBLISHER = """
import rclpy
from geometry_msgs.msg import PoseStamped
rclpy.init()
node = rclpy.create_node("odom_robot")
pub = node.create_publisher(PoseStamped, "/agent_0/pose", 10)
msg = PoseStamped()
msg.header.frame_id = "odom"
msg.pose.position.x = msg.pose.position.y = 0.5
node.create_timer(0.2, lambda: pub.publish(msg))
try:
    rclpy.spin(node)
except KeyboardInterrupt:
    pass
"""


def node(name: str, log: Path, env: dict[str, str], *params: str) -> subprocess.Popen:
    args = [str(BIN / name), "--ros-args"]
    for param in params:
        args += ["-p", param]
    return subprocess.Popen(args, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT)


def test_amcl_style_poses_drive_the_same_episode_as_grid_positions(lively_policy: Path, ros_env: dict[str, str],
                                                                    tmp_path: Path) -> None:
    test_set = make_test_set(tmp_path, 10, 4, 2)
    trace = tmp_path / "trace.jsonl"
    pose = ("pose_with_covariance", "amcl_pose")
    others = [
        node("dcc_agent", tmp_path / "agents.log", ros_env, "agent_ids:=0-3", f"policy:={lively_policy}",
             "num_agents:=4", "publish_goal_pose:=true"),
        node("dcc_fake_robots", tmp_path / "robots.log", ros_env, "num_agents:=4", f"pose_type:={pose[0]}",
             f"pose_topic:={pose[1]}"),
    ]
    try:
        sim = node("dcc_sim", tmp_path / "sim.log", ros_env, f"test_set:={test_set}", f"max_steps:={STEPS}",
                   f"trace_path:={trace}", "pose_source:=robots", f"robot_pose_type:={pose[0]}",
                   f"robot_pose_topic:={pose[1]}", "step_deadline_s:=20.0")
        assert sim.wait(timeout=240) == 0, (tmp_path / "sim.log").read_text()
    finally:
        for proc in others:
            proc.send_signal(signal.SIGINT)
        for proc in others:
            proc.wait(timeout=30)
    run_eval_trace(lively_policy, test_set, tmp_path / "eval.jsonl", max_steps=STEPS)
    got, want = read_trace(trace), read_trace(tmp_path / "eval.jsonl")
    assert len(got) == len(want) == STEPS
    assert got == want
    assert "did not reach their cells" not in (tmp_path / "sim.log").read_text()


def test_a_pose_in_another_frame_is_dropped_and_counted(ros_env: dict[str, str], venv_python: str,
                                                        tmp_path: Path) -> None:
    """A robot that reports in `odom` (no TF lookup here) never counts as placed: the start waits and says why."""
    test_set = make_test_set(tmp_path, 10, 2, 1)
    publisher = subprocess.Popen([venv_python, "-c", ODOM_PUBLISHER], env=ros_env, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL)
    try:
        sim = subprocess.run([str(BIN / "dcc_sim"), "--ros-args", "-p", f"test_set:={test_set}",
                              "-p", "pose_source:=robots", "-p", "start_timeout_s:=6.0"],
                             env=ros_env, capture_output=True, text=True, timeout=120)
    finally:
        publisher.send_signal(signal.SIGINT)
        publisher.wait(timeout=30)
    output = sim.stdout + sim.stderr
    assert sim.returncode == 3, output
    assert "pose-wrong-frame" in output and "'odom'" in output
    assert "robot_pose: [0, 1]" in output

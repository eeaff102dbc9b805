"""`dcc_fake_robots`: simulated robots for the real-robot pose path.

Each robot starts where `/dcc/poses` first puts it, drives toward its latest `/agent_<i>/goal_pose` at a
bounded speed, and reports a noisy pose at `rate_hz`: `geometry_msgs/PoseStamped` on `/agent_<i>/pose`, or, as a
localization stack would, PoseWithCovarianceStamped (`pose_type: pose_with_covariance`, `pose_topic: amcl_pose`). Robots
listed in `stuck_ids` never move (to exercise the simulator's robot deadline).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field

import numpy as np
from geometry_msgs.msg import PoseArray, PoseStamped
from rclpy.node import Node

from .params import declare_config
from .pose_source import MAP_FRAME, POSE_TYPES, pose_of
from .qos import EVENT_QOS, LATCHED_QOS
from .runtime import run_node
from .topics import POSES_TOPIC, goal_pose_topic, robot_pose_topic


@dataclass
class FakeRobotsConfig:
    """The fake robots' ROS parameters (defaults: the `dcc_fake_robots` section of config/swarm.yaml)."""

    num_agents: int = 8
    speed: float = 4.0  # metres per second
    noise_std: float = 0.05  # metres, on every reported pose
    rate_hz: float = 30.0
    seed: int = 0
    stuck_ids: list[int] = field(default_factory=lambda: [-1])  # -1: none (an integer array needs an element)
    pose_type: str = "pose_stamped"  # or pose_with_covariance
    pose_topic: str = "pose"  # under /agent_<i>


class FakeRobots(Node):
    def __init__(self) -> None:
        super().__init__("dcc_fake_robots")
        c = declare_config(self, FakeRobotsConfig)
        self.n = c.num_agents
        self.speed = c.speed
        self.noise = c.noise_std
        self.dt = 1.0 / c.rate_hz
        self.stuck = {int(i) for i in c.stuck_ids if int(i) >= 0}
        self.rng = np.random.default_rng(c.seed)
        self.pos: np.ndarray | None = None  # (n, 2) true metric positions
        self.goal: np.ndarray | None = None
        if c.pose_type not in POSE_TYPES:
            raise ValueError(f"pose_type must be one of {', '.join(POSE_TYPES)}, got {c.pose_type!r}")
        self.pose_type = POSE_TYPES[c.pose_type]
        self.pose_pubs = [self.create_publisher(self.pose_type, robot_pose_topic(i, c.pose_topic), EVENT_QOS)
                          for i in range(self.n)]
        for i in range(self.n):
            self.create_subscription(PoseStamped, goal_pose_topic(i), lambda m, i=i: self.on_goal(i, m), LATCHED_QOS)
        self.create_subscription(PoseArray, POSES_TOPIC, self.on_initial_poses, LATCHED_QOS)
        self.create_timer(self.dt, self.tick)

    def on_initial_poses(self, msg: PoseArray) -> None:
        if self.pos is None and len(msg.poses) == self.n:
            self.pos = np.array([[p.position.x, p.position.y] for p in msg.poses])
            self.goal = self.pos.copy()

    def on_goal(self, agent: int, msg: PoseStamped) -> None:
        if self.goal is not None and agent not in self.stuck:
            self.goal[agent] = (msg.pose.position.x, msg.pose.position.y)

    def tick(self) -> None:
        if self.pos is None:
            return
        delta = self.goal - self.pos
        dist = np.linalg.norm(delta, axis=1, keepdims=True)
        step = np.minimum(dist, self.speed * self.dt)
        self.pos += np.where(dist > 1e-9, delta / np.maximum(dist, 1e-9) * step, 0.0)
        noisy = self.pos + self.rng.normal(0.0, self.noise, self.pos.shape)
        now = self.get_clock().now().to_msg()
        for i, pub in enumerate(self.pose_pubs):
            msg = self.pose_type()
            msg.header.stamp, msg.header.frame_id = now, MAP_FRAME
            pose = pose_of(msg)
            pose.position.x, pose.position.y = float(noisy[i, 0]), float(noisy[i, 1])
            pose.orientation.w = 1.0
            pub.publish(msg)


def main(argv: list[str] | None = None) -> int:
    return run_node("dcc_fake_robots", FakeRobots, argv)


if __name__ == "__main__":
    sys.exit(main())

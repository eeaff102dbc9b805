"""Real robots as the simulator's pose source (`pose_source: robots`).

Each robot reports its pose in the map frame: geometry_msgs/PoseStamped on `/agent_<i>/pose` by default, or
PoseWithCovarianceStamped, what localization publishes (nav2's AMCL: `/agent_<i>/amcl_pose`), with
`robot_pose_type: pose_with_covariance` and `robot_pose_topic: amcl_pose`. The pose is mapped to a cell through
the map's origin and resolution; a report in another frame than `map` is dropped (the simulator looks up no TF).
After each step the simulator publishes the conflict-resolved cells (`/dcc/commanded`) and the next step waits
until every robot stands in its commanded cell, or until the robot deadline: then the world follows the robots.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from geometry_msgs.msg import Pose, PoseStamped, PoseWithCovarianceStamped
from rclpy.node import Node

from .drops import DropCounter
from .geometry import point_to_cell
from .qos import EVENT_QOS
from .topics import robot_pose_topic

Cell = tuple[int, int]
POSE_TYPES = {"pose_stamped": PoseStamped, "pose_with_covariance": PoseWithCovarianceStamped}
MAP_FRAME = "map"


def pose_of(msg: PoseStamped | PoseWithCovarianceStamped) -> Pose:
    return msg.pose.pose if isinstance(msg, PoseWithCovarianceStamped) else msg.pose


class RobotPoses:
    """Latest cell of every robot, and the wait for the robots to reach their commanded cells."""

    def __init__(self, node: Node, num_agents: int, map_shape: tuple[int, int], resolution: float,
                 origin: tuple[float, float], deadline_s: float, drops: DropCounter,
                 on_arrived: Callable[[np.ndarray, list[int]], None], pose_type: str = "pose_stamped",
                 topic: str = "pose") -> None:
        if pose_type not in POSE_TYPES:
            raise ValueError(f"robot_pose_type must be one of {', '.join(POSE_TYPES)}, got {pose_type!r}")
        self.node, self.n, self.shape = node, num_agents, map_shape
        self.resolution, self.origin, self.deadline_s = resolution, origin, deadline_s
        self.drops = drops
        self.on_arrived = on_arrived  # (measured cells, robots that were late) once the wait ends
        self.cells: dict[int, Cell] = {}
        self.commanded: list[Cell] | None = None
        self.driving_since = 0.0
        for i in range(num_agents):
            node.create_subscription(POSE_TYPES[pose_type], robot_pose_topic(i, topic),
                                     lambda m, i=i: self.on_pose(i, m), EVENT_QOS)
        self.timer = node.create_timer(0.1, self.check)
        self.timer.cancel()

    def missing(self) -> list[int]:
        """Robots that have not reported a pose yet."""
        return [i for i in range(self.n) if i not in self.cells]

    def measured(self, fallback: np.ndarray) -> np.ndarray:
        """Every robot's cell; ``fallback``'s row for one that has not reported."""
        return np.array([self.cells.get(i, tuple(map(int, fallback[i]))) for i in range(self.n)], dtype=np.int64)

    def on_pose(self, agent: int, msg: PoseStamped | PoseWithCovarianceStamped) -> None:
        if msg.header.frame_id != MAP_FRAME:
            self.drops.drop("pose-wrong-frame", f"agent {agent} in frame {msg.header.frame_id!r}, not {MAP_FRAME!r}")
            return
        position = pose_of(msg).position
        cell = point_to_cell(position.x, position.y, self.resolution, self.origin)
        if not (0 <= cell[0] < self.shape[0] and 0 <= cell[1] < self.shape[1]):
            self.drops.drop("pose-off-map", f"agent {agent} at ({position.x:.2f}, {position.y:.2f})")
            return
        self.cells[agent] = cell
        if self.commanded is not None:
            self.check()

    def drive(self, commanded: np.ndarray) -> None:
        """Wait for the robots to reach ``commanded`` (the step's resolved cells; published by the caller)."""
        self.commanded = [tuple(map(int, c)) for c in commanded]
        self.driving_since = time.monotonic()
        self.check()

    def check(self) -> None:
        """End the wait once every robot stands in its commanded cell, or when the robot deadline passes."""
        if self.commanded is None:
            self.timer.cancel()
            return
        late = [i for i in range(self.n) if self.cells.get(i) != self.commanded[i]]
        if late and time.monotonic() - self.driving_since < self.deadline_s:
            if self.timer.is_canceled():
                self.timer.reset()  # re-check at the deadline even if no pose arrives
            return
        commanded, self.commanded = np.array(self.commanded, dtype=np.int64), None
        self.timer.cancel()
        self.on_arrived(self.measured(commanded), late)

"""Real robots as the simulator's pose source (`pose_source: robots`).

Each robot reports its pose (geometry_msgs/PoseStamped on `/agent_<i>/pose`, in the map frame); the pose is
mapped to a cell through the map's origin and resolution. After each step the simulator publishes the
conflict-resolved cells (`/dcc/commanded_poses`) and the next step waits until every robot stands in its
commanded cell, or until the robot deadline: then the world follows the robots where they are.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node

from .drops import DropCounter
from .geometry import point_to_cell
from .qos import EVENT_QOS
from .topics import robot_pose_topic

Cell = tuple[int, int]


class RobotPoses:
    """Latest cell of every robot, and the wait for the robots to reach their commanded cells."""

    def __init__(self, node: Node, num_agents: int, map_shape: tuple[int, int], resolution: float,
                 origin: tuple[float, float], deadline_s: float, drops: DropCounter,
                 on_arrived: Callable[[np.ndarray, list[int]], None]) -> None:
        self.node, self.n, self.shape = node, num_agents, map_shape
        self.resolution, self.origin, self.deadline_s = resolution, origin, deadline_s
        self.drops = drops
        self.on_arrived = on_arrived  # (measured cells, robots that were late) once the wait ends
        self.cells: dict[int, Cell] = {}
        self.commanded: list[Cell] | None = None
        self.driving_since = 0.0
        for i in range(num_agents):
            node.create_subscription(PoseStamped, robot_pose_topic(i), lambda m, i=i: self.on_pose(i, m), EVENT_QOS)
        self.timer = node.create_timer(0.1, self.check)
        self.timer.cancel()

    def missing(self) -> list[int]:
        """Robots that have not reported a pose yet."""
        return [i for i in range(self.n) if i not in self.cells]

    def measured(self, fallback: np.ndarray) -> np.ndarray:
        """Every robot's cell; ``fallback``'s row for one that has not reported."""
        return np.array([self.cells.get(i, tuple(map(int, fallback[i]))) for i in range(self.n)], dtype=np.int64)

    def on_pose(self, agent: int, msg: PoseStamped) -> None:
        cell = point_to_cell(msg.pose.position.x, msg.pose.position.y, self.resolution, self.origin)
        if not (0 <= cell[0] < self.shape[0] and 0 <= cell[1] < self.shape[1]):
            self.drops.drop("pose-off-map", f"agent {agent} at ({msg.pose.position.x:.2f}, {msg.pose.position.y:.2f})")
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

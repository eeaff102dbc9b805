"""`dcc_sim`: the step-synchronous grid-world simulator of the swarm.

Publishes the map (nav_msgs/OccupancyGrid, transient local), every agent's Observation of step t, collects
the agents' Actions of step t, applies the world rules of `dcc_core.world` and repeats until all agents
stand on their goals or the step limit. A step advances when every live agent has acted or when the
per-step deadline passes (a missing agent stays put; that is counted and logged). The trace of every step
is written (and flushed) to `trace_path` in the format of `dcc-eval --trace`.
"""

from __future__ import annotations

import json
import secrets
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import rclpy
from dcc_msgs.msg import Action, EpisodeStatus, Observation
from geometry_msgs.msg import Pose, PoseArray
from nav_msgs.msg import OccupancyGrid
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from dcc_core.grid import NUM_ACTIONS, STAY
from dcc_core.trace import TraceWriter
from dcc_core.world import MAPFWorld, fov_neighbors

from .common import (
    GOALS_TOPIC,
    LATCHED_QOS,
    MAP_TOPIC,
    POSES_TOPIC,
    STATUS_TOPIC,
    WRITER_QOS,
    DropCounter,
    action_topic,
    encode_observation,
    observation_topic,
    request_topic,
)
from .instance_source import load_instance


@dataclass
class EpisodeRecord:
    """What the simulator reports about one episode (written to `result_path`)."""

    episode_id: int
    case: int
    num_agents: int
    success: bool = False
    steps: int = 0
    requests: int = 0
    missing_actions: int = 0
    agent_timeouts: int = 0
    lost_agents: list[dict] = field(default_factory=list)
    step_time_ms: list[float] = field(default_factory=list)
    start_wait_s: float = 0.0
    dropped: dict[str, int] = field(default_factory=dict)


class SimNode(Node):
    def __init__(self) -> None:
        super().__init__("dcc_sim")
        self.declare_parameter("test_set", "")
        self.declare_parameter("case", 0)
        self.declare_parameter("map_size", 20)
        self.declare_parameter("num_agents", 8)
        self.declare_parameter("seed", 0)
        self.declare_parameter("density", 0.3)
        self.declare_parameter("max_steps", 0)  # 0: the paper's limit for the map size
        self.declare_parameter("episodes", 1)
        self.declare_parameter("step_deadline_s", 10.0)
        self.declare_parameter("lost_after_steps", 2)
        self.declare_parameter("start_timeout_s", 120.0)
        self.declare_parameter("wait_for_peers", True)
        self.declare_parameter("resolution", 1.0)
        self.declare_parameter("trace_path", "")
        self.declare_parameter("result_path", "")
        self.declare_parameter("instance_path", "")  # .npz of (grid, starts, goals), for renderers
        p = lambda name: self.get_parameter(name).value  # noqa: E731

        self.case = int(p("case"))
        grid, starts, goals = load_instance(str(p("test_set")), self.case, int(p("map_size")), int(p("num_agents")),
                                            int(p("seed")), float(p("density")))
        max_steps = int(p("max_steps")) or None
        self.instance = (grid, starts, goals)
        if p("instance_path"):
            np.savez_compressed(str(p("instance_path")), grid=grid, starts=starts, goals=goals)
        self.world = MAPFWorld(grid, starts, goals, max_steps=max_steps)
        self.n = self.world.num_agents
        self.episodes_left = int(p("episodes"))
        self.step_deadline = float(p("step_deadline_s"))
        self.lost_after = int(p("lost_after_steps"))
        self.start_timeout = float(p("start_timeout_s"))
        self.wait_for_peers = bool(p("wait_for_peers"))
        self.resolution = float(p("resolution"))
        self.trace = TraceWriter(str(p("trace_path")) or None)
        self.result_path = Path(str(p("result_path"))) if p("result_path") else None
        self.drops = DropCounter(self.get_logger())

        self.map_pub = self.create_publisher(OccupancyGrid, MAP_TOPIC, LATCHED_QOS)
        self.status_pub = self.create_publisher(EpisodeStatus, STATUS_TOPIC, LATCHED_QOS)
        self.poses_pub = self.create_publisher(PoseArray, POSES_TOPIC, LATCHED_QOS)
        self.goals_pub = self.create_publisher(PoseArray, GOALS_TOPIC, LATCHED_QOS)
        self.obs_pubs = [self.create_publisher(Observation, observation_topic(i), LATCHED_QOS) for i in range(self.n)]
        self.action_subs = [self.create_subscription(Action, action_topic(i), lambda m, i=i: self.on_action(i, m),
                                                     WRITER_QOS) for i in range(self.n)]

        self.episode_id = 0
        self.record: EpisodeRecord | None = None
        self.actions: dict[int, Action] = {}
        self.missed_in_a_row = np.zeros(self.n, dtype=np.int64)
        self.lost: set[int] = set()
        self.step_started = 0.0
        self.finished = False
        self.created = time.monotonic()
        self.map_pub.publish(self._occupancy_grid())
        self.goals_pub.publish(self._pose_array(self.world.goals))
        self.deadline_timer = self.create_timer(self.step_deadline, self.on_deadline)
        self.deadline_timer.cancel()
        self.start_timer = self.create_timer(0.1, self.try_start)
        self._status(EpisodeStatus.STARTING)
        self.get_logger().info(f"{self.n} agents on {grid.shape[0]}x{grid.shape[1]}, case {self.case}; "
                               "waiting for the agents")

    # --- start-up: wait until every agent (and its peers) are matched -------------------------------
    def peers_matched(self) -> bool:
        for i in range(self.n):
            if self.obs_pubs[i].get_subscription_count() < 1 or self.action_subs[i].get_publisher_count() < 1:
                return False
        if self.wait_for_peers and self.n > 1:
            # Every agent pre-creates its inbox publishers to all others: wait until discovery shows them.
            return all(self.count_publishers(request_topic(i)) >= self.n - 1 for i in range(self.n))
        return True

    def try_start(self) -> None:
        waited = time.monotonic() - self.created
        if not self.peers_matched():
            if waited > self.start_timeout:
                self.get_logger().error(f"agents not matched after {self.start_timeout:.0f}s; giving up")
                self.finish_all(EpisodeStatus.ABORTED)
            return
        self.start_timer.cancel()
        self.start_episode(waited)

    def start_episode(self, start_wait_s: float = 0.0) -> None:
        grid, starts, goals = self.instance
        self.world = MAPFWorld(grid, starts, goals, max_steps=self.world.max_steps)
        # A fresh random id: a restarted simulator never reuses the id of an episode agents remember.
        self.episode_id = secrets.randbelow(2**31 - 1) + 1
        self.record = EpisodeRecord(episode_id=self.episode_id, case=self.case, num_agents=self.n,
                                    start_wait_s=round(start_wait_s, 3))
        self.get_logger().info(f"episode {self.episode_id} starts (peers matched after {start_wait_s:.1f}s)")
        self.publish_step()

    # --- the step loop --------------------------------------------------------------------------------
    def publish_step(self) -> None:
        w = self.world
        obs, _ = w.observe()
        neighbours = fov_neighbors(w.positions)
        self.actions = {}
        self.step_started = time.monotonic()
        for i in range(self.n):
            ids, offsets = neighbours[i]
            self.obs_pubs[i].publish(encode_observation(self.episode_id, w.t, i, obs[i], w.positions[i], w.goals[i],
                                                        int(w.last_actions[i]), ids, offsets))
        self.poses_pub.publish(self._pose_array(w.positions))
        self.deadline_timer.reset()

    def on_action(self, agent: int, msg: Action) -> None:
        if self.record is None or self.finished:
            return
        if msg.agent_id != agent:
            self.drops.drop("action-spoofed-agent", f"agent {msg.agent_id} on agent {agent}'s topic")
            return
        if msg.episode_id != self.episode_id or msg.step != self.world.t:
            self.drops.drop("action-stale", f"agent {agent} episode {msg.episode_id} step {msg.step}")
            return
        if not 0 <= msg.action < NUM_ACTIONS:
            self.drops.drop("action-out-of-range", f"agent {agent} action {msg.action}")
            return
        if agent in self.actions:
            self.drops.drop("action-duplicate", f"agent {agent}")
            return
        if agent in self.lost:
            self.lost.discard(agent)
            self.get_logger().info(f"agent {agent} is back at step {self.world.t}")
        self.actions[agent] = msg
        if all(i in self.actions or i in self.lost for i in range(self.n)):
            self.apply_step()

    def on_deadline(self) -> None:
        if self.record is not None and not self.finished:
            missing = [i for i in range(self.n) if i not in self.actions and i not in self.lost]
            self.get_logger().warning(f"step {self.world.t}: no action from {missing} within "
                                      f"{self.step_deadline:.1f}s; they stay put")
            self.apply_step()

    def apply_step(self) -> None:
        self.deadline_timer.cancel()
        rec, w = self.record, self.world
        assert rec is not None
        elapsed_ms = (time.monotonic() - self.step_started) * 1e3
        actions = np.full(self.n, STAY, dtype=np.int64)
        requests: list[tuple[int, int]] = []
        missing: list[int] = []
        for i in range(self.n):
            msg = self.actions.get(i)
            if msg is None:
                missing.append(i)
                self.missed_in_a_row[i] += 1
                if self.missed_in_a_row[i] >= self.lost_after and i not in self.lost:
                    self.lost.add(i)
                    rec.lost_agents.append({"agent": i, "step": w.t})
                    self.get_logger().warning(f"agent {i} lost at step {w.t}: the swarm goes on without it")
                continue
            self.missed_in_a_row[i] = 0
            actions[i] = msg.action
            requests += [(i, int(j)) for j in msg.requested_ids]
            rec.agent_timeouts += len(msg.timed_out_ids)
        requests.sort()
        positions_before = w.positions.copy()
        result = w.step(actions)
        self.trace.write(self.case, w.t - 1, positions_before, actions, result.rewards, requests)
        rec.steps = w.t
        rec.requests += len(requests)
        rec.missing_actions += len(missing)
        rec.step_time_ms.append(round(elapsed_ms, 3))
        done = result.done or w.t >= w.max_steps
        state = (EpisodeStatus.SUCCEEDED if result.done else EpisodeStatus.TIMED_OUT) if done else EpisodeStatus.RUNNING
        self._status(state, rewards=result.rewards, missing=missing, requests=len(requests))
        if done:
            rec.success = bool(result.done)
            self.end_episode()
        else:
            self.publish_step()

    def end_episode(self) -> None:
        rec = self.record
        assert rec is not None
        rec.dropped = dict(self.drops.counts)
        self.get_logger().info(f"episode {rec.episode_id}: {'success' if rec.success else 'failure'} after "
                               f"{rec.steps} steps, {rec.requests} requests")
        if self.result_path is not None:
            with self.result_path.open("a") as fh:
                fh.write(json.dumps(asdict(rec)) + "\n")
        self.episodes_left -= 1
        if self.episodes_left > 0:
            self.start_episode()
        else:
            self.finished = True

    def finish_all(self, state: int) -> None:
        self.start_timer.cancel()
        self._status(state)
        self.finished = True

    # --- outputs ---------------------------------------------------------------------------------------
    def _status(self, state: int, rewards: np.ndarray | None = None, missing: list[int] | None = None,
                requests: int = 0) -> None:
        msg = EpisodeStatus()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = "map"
        msg.episode_id, msg.step = self.episode_id, self.world.t
        msg.num_agents, msg.max_steps, msg.state = self.n, self.world.max_steps, state
        msg.agents_on_goal = int(self.world.on_goal().sum())
        msg.missing_ids = missing or []
        msg.lost_ids = sorted(self.lost)
        msg.requests = requests
        if rewards is not None:
            msg.rewards = rewards.astype(np.float32).tolist()
        self.status_pub.publish(msg)

    def _occupancy_grid(self) -> OccupancyGrid:
        grid = self.world.grid
        msg = OccupancyGrid()
        msg.header.frame_id = "map"
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.info.resolution = self.resolution
        # Cell (x, y) = (row, column) is data[x * width + y]: rows along the map's y axis.
        msg.info.height, msg.info.width = int(grid.shape[0]), int(grid.shape[1])
        msg.info.origin.orientation.w = 1.0
        msg.data = (grid.astype(np.int8) * 100).ravel().tolist()
        return msg

    def _pose_array(self, cells: np.ndarray) -> PoseArray:
        msg = PoseArray()
        msg.header.frame_id = "map"
        msg.header.stamp = self.get_clock().now().to_msg()
        res = self.resolution
        for x, y in cells:
            pose = Pose()
            pose.position.x, pose.position.y = (float(y) + 0.5) * res, (float(x) + 0.5) * res
            pose.orientation.w = 1.0
            msg.poses.append(pose)
        return msg


def main(argv: list[str] | None = None) -> int:
    rclpy.init(args=argv)
    try:
        node = SimNode()
    except (ValueError, FileNotFoundError) as err:
        print(f"dcc_sim: {err}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    try:
        while rclpy.ok() and not node.finished:
            rclpy.spin_once(node, timeout_sec=0.1)
        # Let the last status reach late subscribers (it is latched, but the process must live to serve it).
        end = time.monotonic() + 0.5
        while rclpy.ok() and time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.trace.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""`dcc_sim`: the step-synchronous grid-world simulator of the swarm.

Publishes the map (nav_msgs/OccupancyGrid, transient local), every agent's Observation of step t, collects
the agents' Actions of step t, applies the world rules of `dcc_core.world.mapf` and repeats until all agents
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
from dcc_msgs.msg import Action, EpisodeStatus, Observation
from geometry_msgs.msg import Pose, PoseArray
from nav_msgs.msg import OccupancyGrid
from rclpy.executors import Executor
from rclpy.node import Node
from std_msgs.msg import Bool

from dcc_core.data.trace import TraceWriter
from dcc_core.episode import Episode
from dcc_core.planning.shield import (
    DEFAULT_RESCUE_AFTER,
    DEFAULT_RESCUE_STEPS,
    DEFAULT_STALL_STEPS,
    ShieldConfig,
)
from dcc_core.world.grid import NUM_ACTIONS, STAY
from dcc_core.world.mapf import MAPFWorld, TaskSource, fov_neighbours
from dcc_core.world.tasks import task_source

from . import wire
from .auth import bad_mac_kind, swarm_key
from .drops import DropCounter
from .geometry import cell_center
from .instance_source import load_instance
from .params import declare_config
from .pose_source import RobotPoses
from .qos import INBOX_QOS, LATCHED_QOS
from .runtime import run_node, spin_while
from .topics import (
    COMMANDED_TOPIC,
    GOALS_TOPIC,
    MAP_TOPIC,
    MONITOR_READY_TOPIC,
    POSES_TOPIC,
    STATUS_TOPIC,
    action_topic,
    observation_topic,
    ready_topic,
)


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
    rejoined_agents: list[dict] = field(default_factory=list)
    step_time_ms: list[float] = field(default_factory=list)
    start_wait_s: float = 0.0
    start_phases: dict[str, float] = field(default_factory=dict)  # seconds until each start condition held
    dropped: dict[str, int] = field(default_factory=dict)
    # The distributed shield: the agents' own traffic, and the audit of what they agreed (must stay 0).
    shield_messages: int = 0
    shield_bytes: int = 0
    shield_rounds: list[int] = field(default_factory=list)  # per step, the most any agent used
    conflicts: int = 0
    conflict_log: list[dict] = field(default_factory=list)  # the first conflicts: step, agents, cells
    finished: bool = False  # false: the simulator was stopped mid-episode (the record ends at `steps`)
    # Lifelong MAPF: goals reached (in all, per agent), each with its step and cell, and goals per step.
    lifelong: bool = False
    goals_reached: int = 0
    goals_reached_per_agent: list[int] = field(default_factory=list)
    reached_log: list[list[int]] = field(default_factory=list)  # [step, agent, x, y] per goal reached
    throughput: float = 0.0


@dataclass
class SimConfig:
    """The simulator's ROS parameters (defaults: the `dcc_sim` section of config/swarm.yaml)."""

    test_set: str = ""
    instance_file: str = ""  # .npz of (grid, starts, goals), e.g. dcc-swarm --map's
    case: int = 0
    map_size: int = 20
    num_agents: int = 8
    seed: int = 0
    density: float = 0.3
    max_steps: int = 0  # 0: the paper's limit for the map size
    episodes: int = 1
    step_deadline_s: float = 10.0
    lost_after_steps: int = 2
    start_timeout_s: float = 180.0  # forked agents match in seconds (64: about 14 s)
    wait_for_peers: bool = True
    wait_for_monitor: bool = False  # the first episode also waits for the monitor's ready (dcc-swarm, the launch file)
    resolution: float = 1.0
    origin_x: float = 0.0  # metres: the map frame's point at cell (0, 0)'s corner
    origin_y: float = 0.0
    trace_path: str = ""
    result_path: str = ""
    instance_path: str = ""  # .npz of (grid, starts, goals), for renderers
    # "grid": positions are the simulator's own; "robots": every agent's cell comes from its robot's
    # geometry_msgs/PoseStamped on /agent_<i>/pose, mapped through the map's origin and resolution.
    pose_source: str = "grid"
    robot_deadline_s: float = 30.0
    robot_pose_type: str = "pose_stamped"  # or pose_with_covariance (localization's output, e.g. AMCL)
    robot_pose_topic: str = "pose"  # under /agent_<i>: e.g. amcl_pose
    # "cs-pibt": the world's conflict rule becomes CS-PIBT over the agents' Q values (dcc_core.planning.shield).
    # "distributed": the agents agree on their moves themselves; the simulator applies and audits them.
    shield: str = "none"
    shield_stall_steps: int = DEFAULT_STALL_STEPS
    shield_top_priority: bool = False
    shield_rescue_after: int = DEFAULT_RESCUE_AFTER
    shield_rescue_steps: int = DEFAULT_RESCUE_STEPS
    # Lifelong MAPF: an agent on its goal gets its next one (dcc_core.world.tasks) in its next Observation;
    # the episode runs max_steps steps.
    lifelong: bool = False
    tasks: str = "seeded"  # or a task file
    task_seed: int = 0


class SimNode(Node):
    def __init__(self) -> None:
        super().__init__("dcc_sim")
        c = declare_config(self, SimConfig)

        self.case = c.case
        grid, starts, goals = load_instance(c.test_set, self.case, c.map_size, c.num_agents, c.seed, c.density,
                                            c.instance_file)
        self.max_steps = c.max_steps or None
        self.instance = (grid, starts, goals)
        if c.instance_path:
            np.savez_compressed(c.instance_path, grid=grid, starts=starts, goals=goals)
        self.n = len(starts)
        self.episodes_left = c.episodes
        self.step_deadline = c.step_deadline_s
        self.lost_after = c.lost_after_steps
        self.start_timeout = c.start_timeout_s
        self.wait_for_peers = c.wait_for_peers
        self.resolution = c.resolution
        self.origin = (c.origin_x, c.origin_y)
        self.trace = TraceWriter(c.trace_path or None)
        self.result_path = Path(c.result_path) if c.result_path else None
        self.drops = DropCounter(self.get_logger())
        self.key = swarm_key()
        if c.pose_source not in ("grid", "robots"):
            raise ValueError(f"pose_source must be 'grid' or 'robots', got {c.pose_source!r}")
        self.shield_config = ShieldConfig(c.shield, c.shield_stall_steps, c.shield_top_priority,
                                          c.shield_rescue_after, c.shield_rescue_steps)
        self.distributed = c.shield == "distributed"
        self.central_shield = c.shield not in ("none", "distributed")  # this node shields the agents' actions
        if c.lifelong and c.max_steps < 1:
            raise ValueError("lifelong episodes need max_steps >= 1 (the steps they run)")
        self.lifelong, self.tasks_spec, self.task_seed = c.lifelong, c.tasks, c.task_seed
        self.episode = Episode(grid, starts, goals, self.max_steps, self.shield_config, self._tasks())

        self.map_pub = self.create_publisher(OccupancyGrid, MAP_TOPIC, LATCHED_QOS)
        self.status_pub = self.create_publisher(EpisodeStatus, STATUS_TOPIC, LATCHED_QOS)
        self.poses_pub = self.create_publisher(PoseArray, POSES_TOPIC, LATCHED_QOS)
        self.goals_pub = self.create_publisher(PoseArray, GOALS_TOPIC, LATCHED_QOS)
        self.obs_pubs = [self.create_publisher(Observation, observation_topic(i), LATCHED_QOS) for i in range(self.n)]
        self.commanded_pub = self.create_publisher(PoseArray, COMMANDED_TOPIC, LATCHED_QOS)
        self.robots = (RobotPoses(self, self.n, grid.shape, c.resolution, self.origin, c.robot_deadline_s,
                                  self.drops, self.on_robots_arrived, c.robot_pose_type, c.robot_pose_topic)
                       if c.pose_source == "robots" else None)
        self.ready: set[int] = set()
        self.monitor_ready = not c.wait_for_monitor
        if c.wait_for_monitor:  # the latest monitor's word: a restarted one says false until it has caught up
            self.create_subscription(Bool, MONITOR_READY_TOPIC, lambda m: setattr(self, "monitor_ready", m.data),
                                     LATCHED_QOS)
        for i in range(self.n):
            self.create_subscription(Bool, ready_topic(i), lambda m, i=i: m.data and self.ready.add(i), LATCHED_QOS)
        # Observations and actions go as raw CDR (`wire`): rclpy's Python messages cost more than the step.
        self.action_subs = [self.create_subscription(Action, action_topic(i), lambda d, i=i: self.on_action(i, d),
                                                     INBOX_QOS, raw=True) for i in range(self.n)]

        self.episode_id = 0
        self.record: EpisodeRecord | None = None
        self.actions: dict[int, wire.WireAction] = {}
        self.missed_in_a_row = np.zeros(self.n, dtype=np.int64)
        self.lost: set[int] = set()
        self.step_started = 0.0
        self.finished = False
        self.exit_code = 0  # run_node's exit status: 3 when the episode never started
        self.start_phases: dict[str, float] = {}  # what the start waited for -> seconds until it was complete
        self.created = time.monotonic()
        self.map_pub.publish(self._occupancy_grid())
        self.goals_pub.publish(self._pose_array(self.world.goals))
        self.poses_pub.publish(self._pose_array(self.world.positions))  # where (simulated) robots start
        self.deadline_timer = self.create_timer(self.step_deadline, self.on_deadline)
        self.deadline_timer.cancel()
        self.start_timer = self.create_timer(0.1, self.try_start)
        self._status(EpisodeStatus.STARTING)
        self.get_logger().info(f"{self.n} agents on {grid.shape[0]}x{grid.shape[1]}, case {self.case}; "
                               "waiting for the agents")

    @property
    def world(self) -> MAPFWorld:
        return self.episode.world

    def _tasks(self) -> TaskSource | None:
        """A fresh task source per episode (lifelong), the same as dcc-eval --lifelong --tasks builds."""
        return task_source(self.tasks_spec, self.task_seed) if self.lifelong else None

    # --- start-up: wait until every agent (and its peers) are matched -------------------------------
    def unmatched(self) -> dict[str, list[int]]:
        """Which agents still keep the episode from starting, by what is missing (empty lists: none)."""
        report = {
            "observation_reader": [i for i in range(self.n) if self.obs_pubs[i].get_subscription_count() < 1],
            "action_writer": [i for i in range(self.n) if self.action_subs[i].get_publisher_count() < 1],
            # Each agent reports ready once its own writers see their readers (peers and monitor).
            "not_ready": [i for i in range(self.n) if self.wait_for_peers and i not in self.ready],
        }
        if self.robots is not None:
            report["robot_pose"] = self.robots.missing()
        return report

    def peers_matched(self) -> bool:
        return not any(self.unmatched().values()) and self.monitor_ready

    def try_start(self) -> None:
        waited = time.monotonic() - self.created
        phases = {**self.unmatched(), "monitor": [] if self.monitor_ready else [-1]}
        for kind, ids in phases.items():  # the phases of the start, logged as each completes
            if not ids and kind not in self.start_phases:
                self.start_phases[kind] = round(waited, 2)
                self.get_logger().info(f"start: {kind} complete after {waited:.1f}s")
        if not self.peers_matched():
            if waited > self.start_timeout:
                # The run never started: say who was missing, in the log and in the results file, and exit 3.
                report = self.unmatched()
                agents = sorted(set().union(*report.values()))
                detail = "; ".join([f"{kind}: {ids}" for kind, ids in report.items() if ids]
                                   + ([] if self.monitor_ready else ["the monitor not ready"]))
                self.get_logger().error(f"agents {agents} not matched after {self.start_timeout:.0f}s ({detail}); "
                                        "giving up")
                if self.result_path is not None:
                    with self.result_path.open("a") as fh:
                        fh.write(json.dumps({"start_failure": {"waited_s": round(waited, 1), "agents": agents,
                                                               **report}}) + "\n")
                self.exit_code = 3
                self.finish_all(EpisodeStatus.ABORTED)
            return
        self.start_timer.cancel()
        self.start_episode(waited)

    def start_episode(self, start_wait_s: float = 0.0) -> None:
        grid, starts, goals = self.instance
        # Fresh shield priorities and task stream.
        self.episode = Episode(grid, starts, goals, self.max_steps, self.shield_config, self._tasks())
        if self.robots is not None:
            measured = self.robots.measured(starts)
            if not np.array_equal(measured, starts):
                self.get_logger().warning("robots are not on the instance's start cells; starting from where they are")
                self.world.set_positions(measured)
        # A fresh random id: a restarted simulator never reuses the id of an episode agents remember.
        self.episode_id = secrets.randbelow(2**31 - 1) + 1
        self.record = EpisodeRecord(episode_id=self.episode_id, case=self.case, num_agents=self.n,
                                    start_wait_s=round(start_wait_s, 3), start_phases=dict(self.start_phases),
                                    lifelong=self.lifelong, goals_reached_per_agent=[0] * self.n)
        self.get_logger().info(f"episode {self.episode_id} starts (peers matched after {start_wait_s:.1f}s)")
        self.publish_step()

    # --- the step loop --------------------------------------------------------------------------------
    def publish_step(self) -> None:
        w = self.world
        obs, _ = w.observe()
        neighbours = fov_neighbours(w.positions)
        self.actions = {}
        self.step_started = time.monotonic()
        head, lost = wire.header(*self.get_clock().now().seconds_nanoseconds()), sorted(self.lost)
        for i in range(self.n):
            ids, offsets = neighbours[i]
            self.obs_pubs[i].publish(wire.encode_observation(head, self.key, self.episode_id, w.t, i, obs[i],
                                                             w.positions[i], w.goals[i], int(w.last_actions[i]),
                                                             ids, offsets, lost))
        self.poses_pub.publish(self._pose_array(w.positions))
        # Step 0 gets a longer deadline: the first messages on fresh endpoints travel slower.
        first = w.t == 0
        self.deadline_timer.cancel()
        self.deadline_timer.timer_period_ns = int(self.step_deadline * (3.0 if first else 1.0) * 1e9)
        self.deadline_timer.reset()

    def on_action(self, agent: int, data: bytes) -> None:
        if self.record is None or self.finished:
            return
        try:
            msg = wire.decode_action(data)
        except wire.WireError as err:
            self.drops.drop("malformed-action", f"on agent {agent}'s topic: {err}")
            return
        if not wire.mac_ok(self.key, msg.signed, msg.mac):
            self.drops.drop(bad_mac_kind("action", self.key), f"on agent {agent}'s topic")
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
        if self.central_shield and (len(msg.q_values) != NUM_ACTIONS
                                        or not np.isfinite(np.asarray(msg.q_values, dtype=np.float32)).all()):
            self.drops.drop("action-bad-q", f"agent {agent}: {len(msg.q_values)} Q values or non-finite ones")
            return
        if agent in self.actions:
            self.drops.drop("action-duplicate", f"agent {agent}")
            return
        if agent in self.lost:
            self.lost.discard(agent)
            self.record.rejoined_agents.append({"agent": agent, "step": self.world.t})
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
        q = np.zeros((self.n, NUM_ACTIONS), dtype=np.float32)  # the shield's preferences (the agents' Q values)
        requests: list[tuple[int, int]] = []
        missing: list[int] = []
        agreed = np.full(self.n, STAY, dtype=np.int64)  # distributed: the policies' own actions, for the trace
        rounds = 0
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
            if self.central_shield:
                q[i] = msg.q_values  # checked on arrival: 5 finite values
            requests += [(i, int(j)) for j in msg.requested_ids]
            rec.agent_timeouts += len(msg.timed_out_ids)
            if self.distributed:
                agreed[i] = msg.proposed_action if 0 <= msg.proposed_action < NUM_ACTIONS else msg.action
                rec.shield_messages += msg.shield_messages
                rec.shield_bytes += msg.shield_bytes
                rounds = max(rounds, msg.shield_rounds)
        if self.distributed:
            rec.shield_rounds.append(rounds)
        # Agents without an action stay and cannot be pushed: obstacles to the others.
        conflicts = self.episode.conflicts.count
        step = self.episode.step(actions, q if self.central_shield else None, requests,
                                 pinned=np.isin(np.arange(self.n), missing),
                                 proposed=agreed if self.distributed else None)
        if self.episode.conflicts.count > conflicts:
            entry = self.episode.conflicts.log[-1] if self.episode.conflicts.log else {"step": step.t}
            self.get_logger().error(f"step {step.t}: agreed moves of agents {entry.get('agents')} conflict "
                                    f"(cells {entry.get('cells')}); they stay")
        rec.conflicts, rec.conflict_log = self.episode.conflicts.count, self.episode.conflicts.log
        if step.reached is not None and step.reached.any():  # lifelong: the next Observations carry the new goals
            rec.reached_log = [[t, i, x, y] for t, i, (x, y) in w.reached_log]
            rec.goals_reached = int(w.goals_reached.sum())
            rec.goals_reached_per_agent = w.goals_reached.tolist()
            self.goals_pub.publish(self._pose_array(w.goals))
        if self.lifelong:
            rec.throughput = rec.goals_reached / max(w.t, 1)
        self.trace.write(self.case, *step.trace_step)
        rec.steps = w.t
        rec.requests += len(step.requests)
        rec.missing_actions += len(missing)
        rec.step_time_ms.append(round(elapsed_ms, 3))
        state = (EpisodeStatus.SUCCEEDED if step.done else EpisodeStatus.TIMED_OUT) if self.episode.over \
            else EpisodeStatus.RUNNING
        self._status(state, rewards=step.rewards, missing=missing, requests=len(step.requests))
        if self.episode.over:
            rec.success = bool(step.done)
            self.end_episode()
        elif self.robots is not None:
            # The conflict-resolved cells are the robots' commands; the next step waits for them to arrive.
            self.commanded_pub.publish(self._pose_array(w.positions))
            self.robots.drive(w.positions)
        else:
            self.publish_step()

    def on_robots_arrived(self, measured: np.ndarray, late: list[int]) -> None:
        if late:
            try:
                self.world.set_positions(measured)  # the world follows the robots, not the plan
            except ValueError as err:
                self.get_logger().warning(f"robots {late} off their cells and the measured cells are invalid "
                                          f"({err}); keeping the commanded cells")
            self.get_logger().warning(f"step {self.world.t}: robots {late} did not reach their cells in time")
        self.publish_step()

    def write_record(self) -> None:
        rec = self.record
        if rec is None or self.result_path is None:
            return
        rec.dropped = dict(self.drops.counts)
        with self.result_path.open("a") as fh:
            fh.write(json.dumps(asdict(rec)) + "\n")
        self.record = None

    def end_episode(self) -> None:
        rec = self.record
        assert rec is not None
        rec.finished = True
        self.get_logger().info(f"episode {rec.episode_id}: {'success' if rec.success else 'failure'} after "
                               f"{rec.steps} steps, {rec.requests} requests")
        self.write_record()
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
        msg.episode_requests = self.record.requests if self.record is not None else 0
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
        msg.info.origin.position.x, msg.info.origin.position.y = self.origin
        msg.info.origin.orientation.w = 1.0
        msg.data = (grid.astype(np.int8) * 100).ravel().tolist()
        return msg

    def _pose_array(self, cells: np.ndarray) -> PoseArray:
        msg = PoseArray()
        msg.header.frame_id = "map"
        msg.header.stamp = self.get_clock().now().to_msg()
        for cell in cells:
            pose = Pose()
            pose.position.x, pose.position.y = cell_center(cell, self.resolution, self.origin)
            pose.orientation.w = 1.0
            msg.poses.append(pose)
        return msg


def spin_until_finished(executor: Executor, node: SimNode) -> None:
    spin_while(executor, lambda: not node.finished)
    # Let the last status reach late subscribers (it is latched, but the process must live to serve it).
    end = time.monotonic() + 0.5
    spin_while(executor, lambda: time.monotonic() < end, period_s=0.05)


def close(node: SimNode) -> None:
    node.write_record()  # an interrupted episode still leaves its record
    node.trace.close()


def main(argv: list[str] | None = None) -> int:
    return run_node("dcc_sim", SimNode, argv, spin=spin_until_finished, close=close)


if __name__ == "__main__":
    sys.exit(main())

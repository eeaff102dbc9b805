"""`dcc_agent`: one DCC agent as an rclpy node holding a TorchScript policy.

Per step t, driven by the messages that arrive (no fixed sleeps):
  1. Observation(t) from the simulator (it also names the agents declared lost: nobody waits for them)
     -> `propose`: message e_i and the scope C_i.
  2. Round 1: one Request to every FOV neighbour j (FOV is symmetric, so j expects exactly one Request from
     each of its own FOV neighbours): with e_i if j is in C_i, else an empty decline notice.
  3. When every FOV neighbour has been heard (or the bounded wait ran out): `answer` the requests with
     e1_i and send a Reply to each requester.
  4. When every j in C_i has replied (or the bounded wait ran out): `decide` -> action, next hidden state;
     publish the Action.
Messages that do not belong to the current step are dropped, counted by kind and logged once.

Several agents can share one process (`agent_ids` parameter): one policy file, one executor.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
import rclpy
import torch
from dcc_msgs.msg import Action, Observation, Reply, Request, ShieldMessage
from geometry_msgs.msg import Point, PoseArray, PoseStamped
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from std_msgs.msg import Bool, String
from visualization_msgs.msg import Marker, MarkerArray

from dcc_core.planning.distributed_shield import (
    DEFAULT_COMMIT_DEPTH,
    DEFAULT_FLOOD_ROUNDS,
    DEFAULT_RESCUE_AFTER,
    DEFAULT_RESCUE_STEPS,
    DEFAULT_STALL_STEPS,
    ShieldAgent,
    ShieldMemory,
    check_shield_settings,
    decode_payload,
    encode_payload,
    kind_of,
    make_agent,
    step_action,
)
from dcc_core.policy import configure_determinism, load_any_policy
from dcc_core.policy.protocol import COMM_MODES
from dcc_core.world.grid import NUM_ACTIONS

from . import wire
from .agent_ids import parse_agent_ids
from .auth import bad_mac_kind, swarm_key
from .drops import DropCounter
from .geometry import cell_center
from .params import declare_config
from .qos import LATCHED_QOS, LATCHED_READER_QOS, PEER_WRITER_QOS, WRITER_QOS, inbox_qos, writer_qos
from .runtime import checked_executor_kind, run_nodes, spin_while
from .topics import (
    COMMANDED_TOPIC,
    MONITOR_HELLO_TOPIC,
    MONITOR_NODE,
    action_topic,
    goal_pose_topic,
    markers_topic,
    monitor_ack_topic,
    observation_topic,
    ready_topic,
    reply_topic,
    request_topic,
    shield_topic,
)
from .wire import MESSAGE_SIZE, AgentObservation

ProtocolMessage = wire.WireRequest | wire.WireReply

FAULT_CONTROL_ENV = "DCC_FAULT_CONTROL"  # a file of loss and delay to apply now (scripts/soak.py writes it)
READY_REPORT_S = 15.0  # a start barrier still waiting after this long logs, once, which writers lack readers
DELAY_TICK_S = 0.01  # how often injected delays are checked while messages wait


class Phase(Enum):
    """Where an agent's step stands: the protocol's two message rounds, then its action."""

    REQUESTS = "requests"  # proposed and sent round 1; hearing a request or decline from every neighbour
    REPLIES = "replies"  # answered and sent round 2; waiting for the replies of the neighbours it requested
    SHIELD = "shield"  # decided; agreeing on the move with the neighbours (the distributed shield's rounds)
    DONE = "done"  # decided and published the action; later messages of this step are stale


@dataclass
class StepWork:
    """What one agent holds while it works on one step."""

    obs: AgentObservation
    started: float
    e: torch.Tensor
    neighbours: dict[int, tuple[int, int]]  # id -> offset (neighbour - self)
    scope: list[int]  # C_i, ascending
    heard: set[int] = field(default_factory=set)
    requests: dict[int, np.ndarray] = field(default_factory=dict)  # requester -> e_j
    replies: dict[int, np.ndarray] = field(default_factory=dict)  # replier -> e1_j
    phase: Phase = Phase.REQUESTS
    e1: torch.Tensor | None = None  # the answer that ended the request round
    timed_out: set[int] = field(default_factory=set)
    connect_waited: set[Phase] = field(default_factory=set)  # rounds whose wait went on past its bound
    proposed: int = -1  # the policy's own action, under the distributed shield
    q: torch.Tensor | None = None
    shield: ShieldAgent | None = None
    shield_round: int = 0
    shield_later: list[wire.WireShield] = field(default_factory=list)  # messages of later shield rounds


@dataclass
class Outbox:
    """One round's publisher to one peer (it publishes bytes built by `wire`)."""

    publisher: rclpy.publisher.Publisher


@dataclass
class AgentConfig:
    """The agent's ROS parameters, declared on the host node (see `main`; defaults: the `dcc_agent_host` section
    of config/swarm.yaml)."""

    num_agents: int = 0
    comm_mode: str = ""  # empty: the policy file's own mode
    request_timeout_s: float = 2.0
    reply_timeout_s: float = 2.0
    # A wait goes on, up to this long after the step's observation, for a neighbour whose channel to us is not
    # proven yet (never heard from, no publishers created ahead): in large swarms publishers to new neighbours
    # are created when first needed, and discovery can take longer than a bounded wait.
    connect_timeout_s: float = 6.0
    best_effort: bool = False
    publish_markers: bool = False
    resolution: float = 1.0
    publish_goal_pose: bool = False  # real robots: relay the commanded cell as this robot's goal pose
    # Fault injection on this agent's incoming protocol messages (tests, robustness studies).
    inject_drop_rate: float = 0.0
    inject_delay_s: float = 0.0
    inject_seed: int = 0
    inbox_readers: int = 1  # readers each inbox publisher must match before "ready" (2: the peer and a monitor)
    # "distributed": after deciding, agree on a conflict-free joint move with the neighbours over the shield
    # topic (dcc_core.planning.distributed_shield); "none": send the policy's action (the simulator's rule applies).
    shield: str = "none"
    shield_stall_steps: int = DEFAULT_STALL_STEPS
    shield_rescue_after: int = DEFAULT_RESCUE_AFTER  # no closer for this many steps: lead a local rescue plan
    shield_rescue_steps: int = DEFAULT_RESCUE_STEPS
    shield_flood_rounds: int = DEFAULT_FLOOD_ROUNDS
    shield_commit_depth: int = DEFAULT_COMMIT_DEPTH
    shield_timeout_s: float = 1.0  # bounded wait of each shield round; then the agent plans without the missing


class AgentNode(Node):
    def __init__(self, agent_id: int, policy, config: AgentConfig) -> None:  # noqa: ANN001
        # No parameter services and no /rosout writer (the log goes to the console): every endpoint of every
        # agent process is one more for discovery to announce and match across the swarm.
        super().__init__(f"dcc_agent_{agent_id}", namespace=f"agent_{agent_id}", start_parameter_services=False,
                         enable_rosout=False)
        self.agent_id = agent_id
        self.num_agents = config.num_agents
        if self.num_agents and not 0 <= agent_id < self.num_agents:
            raise ValueError(f"agent id {agent_id} out of range for num_agents={self.num_agents}")
        self.policy = policy
        self.comm_mode = config.comm_mode or str(policy.comm_mode)
        if self.comm_mode not in COMM_MODES:
            raise ValueError(f"unknown comm_mode {self.comm_mode!r} ({', '.join(COMM_MODES)})")
        self.request_timeout = config.request_timeout_s
        self.reply_timeout = config.reply_timeout_s
        self.connect_timeout = config.connect_timeout_s
        # Per round: the peers whose channel to this agent is proven, by a message heard on it or by the start
        # barrier (publishers created ahead, `ensure_peer_publishers`).
        self.seen_requesters: set[int] = set()
        self.seen_repliers: set[int] = set()
        self.connect_waits = 0  # bounded waits extended for a neighbour not yet connected
        self.best_effort = config.best_effort
        if config.shield not in ("none", "distributed"):
            raise ValueError(f"agent shield must be 'none' or 'distributed', got {config.shield!r} (the central "
                             "cs-pibt shield runs in the simulator)")
        check_shield_settings(config.shield_stall_steps, config.shield_rescue_after, config.shield_rescue_steps,
                              config.shield_flood_rounds, config.shield_commit_depth)
        if config.shield_timeout_s <= 0:
            raise ValueError(f"shield_timeout_s must be > 0, got {config.shield_timeout_s}")
        self.shield_config = config
        self.distributed = config.shield == "distributed"
        self.shield_memory = self._new_shield_memory()
        self._shield_goal: tuple[int, int] | None = None  # lifelong: the goal the memory measures towards
        self.shield_out: dict[int, Outbox] = {}
        self.seen_shielders: set[int] = set()
        self.shield_early: dict[tuple[int, int], list[wire.WireShield]] = {}
        self.publish_markers = config.publish_markers
        self.resolution = config.resolution

        self.drops = DropCounter(self.get_logger())
        self.key = swarm_key()
        self.lost_peers: frozenset[int] = frozenset()
        self.drop_rate, self.delay_s = config.inject_drop_rate, config.inject_delay_s
        if not 0.0 <= self.drop_rate < 1.0 or self.delay_s < 0.0:
            raise ValueError("inject_drop_rate must be in [0, 1) and inject_delay_s >= 0")
        self.inject_rng = np.random.default_rng([config.inject_seed, agent_id])
        self.injected = 0
        # Delayed messages wait here, in arrival order, for one timer that runs only while any wait (one timer per
        # message would pile up thousands of timers in a burst).
        self.delayed: deque[tuple[float, Callable[[bytes], None], bytes]] = deque()
        self.delay_timer = self.create_timer(DELAY_TICK_S, self.deliver_delayed)
        self.delay_timer.cancel()
        # Loss and delay that change while the agent runs (a soak's bursts): the JSON file {"drop_rate", "delay_s"}
        # that DCC_FAULT_CONTROL names, read again whenever it changes. Nothing is read unless it is set.
        self.fault_control = os.environ.get(FAULT_CONTROL_ENV, "")
        self.fault_control_mtime = 0
        if self.fault_control:
            self.create_timer(0.5, self.read_fault_control)
        self.hidden = torch.zeros(int(policy.hidden_size))
        self.episode_id: int | None = None
        self.work: StepWork | None = None
        self.early: dict[tuple[int, int], list[ProtocolMessage]] = {}
        # Per peer, created when first needed (or all at start-up, ``precreate_publishers``).
        self.request_out: dict[int, Outbox] = {}
        self.reply_out: dict[int, Outbox] = {}
        self.last_done_step = -1  # last step of the current episode this agent acted on

        self.action_pub = self.create_publisher(Action, action_topic(agent_id), WRITER_QOS)
        self.marker_pub = (self.create_publisher(MarkerArray, markers_topic(agent_id), LATCHED_QOS)
                           if self.publish_markers else None)
        # Raw CDR on the per-step topics: `wire` decodes the few fields needed into numpy views, which costs a
        # fraction of rclpy building a Python message field by field.
        self.create_subscription(Observation, observation_topic(agent_id), self.on_observation, LATCHED_READER_QOS,
                                 raw=True)
        if config.publish_goal_pose:
            self.goal_pub = self.create_publisher(PoseStamped, goal_pose_topic(agent_id), LATCHED_QOS)
            self.create_subscription(PoseArray, COMMANDED_TOPIC, self.on_commanded, LATCHED_QOS)
        self.create_subscription(Request, request_topic(agent_id), lambda d: self.inject(d, self.on_request_cdr),
                                 inbox_qos(self.best_effort), raw=True)
        self.create_subscription(Reply, reply_topic(agent_id), lambda d: self.inject(d, self.on_reply_cdr),
                                 inbox_qos(self.best_effort), raw=True)
        if self.distributed:
            self.create_subscription(ShieldMessage, shield_topic(agent_id),
                                     lambda d: self.inject(d, self.on_shield_cdr), inbox_qos(self.best_effort),
                                     raw=True)
        self.ready_pub = self.create_publisher(Bool, ready_topic(agent_id), LATCHED_QOS)
        self.inbox_readers = config.inbox_readers
        self.ready_since, self.ready_reported = time.monotonic(), False
        self.ready_timer = self.create_timer(0.2, self.check_ready)
        # A (re)started monitor may count only once this agent's writers have matched its readers on this side: a
        # writer that matches a reader late sends it only its last few samples. The monitor's hello names its run;
        # the agent acks it once each of its writers has matched a reader of that monitor.
        self.monitor_ack_pub = self.create_publisher(String, monitor_ack_topic(agent_id), LATCHED_QOS)
        self.monitor_hello, self.monitor_acked = "", ""
        self.acked_monitors: set[bytes] = set()  # participants of monitors acked before, whose readers linger
        self.hello_matched: dict[str, set[bytes]] = {}  # writer topic -> the new monitor participants it matched
        self.create_subscription(String, MONITOR_HELLO_TOPIC, self.on_monitor_hello, LATCHED_QOS)
        self.monitor_timer = self.create_timer(0.25, self.check_monitor_matched)
        self.monitor_timer.cancel()
        # One periodic watchdog bounds every wait against a deadline held here: re-arming a one-shot timer
        # twice per step woke the executor's timer thread twice per step; the watchdog wakes a few times
        # per timeout, so a wait ends between 1 and 1.25 times its bound.
        self.wait_deadline: float | None = None
        self.wait_timer = self.create_timer(max(min(self.request_timeout, self.reply_timeout) / 4, 1e-3),
                                            self.on_wait_timeout)
        self.one_hot = [torch.zeros(NUM_ACTIONS)] + [torch.eye(NUM_ACTIONS)[a].clone() for a in range(NUM_ACTIONS)]

    # --- publishers to neighbours, created when first needed ---------------------------------------
    def _outbox(self, table: dict[int, Outbox], msg_type: type[Request] | type[Reply] | type[ShieldMessage],
                topic_of, peer: int) -> Outbox:  # noqa: ANN001
        box = table.get(peer)
        if box is None:
            reliable = WRITER_QOS if msg_type is ShieldMessage else PEER_WRITER_QOS
            box = table[peer] = Outbox(self.create_publisher(msg_type, topic_of(peer),
                                                             writer_qos(self.best_effort, reliable)))
        return box

    def ensure_peer_publishers(self, peers: range | list[int]) -> None:
        """Create round-1 and round-2 publishers ahead of the first step (the launcher does this). Every peer does
        the same, and the simulator starts only once all these channels have matched, so each peer's channel to
        this agent counts as proven from the start."""
        for j in peers:
            if j != self.agent_id:
                self._outbox(self.request_out, Request, request_topic, j)
                self._outbox(self.reply_out, Reply, reply_topic, j)
                self.seen_requesters.add(j)
                self.seen_repliers.add(j)
                if self.distributed:
                    self._outbox(self.shield_out, ShieldMessage, shield_topic, j)
                    self.seen_shielders.add(j)

    def read_fault_control(self) -> None:
        try:
            mtime = os.stat(self.fault_control).st_mtime_ns
            if mtime == self.fault_control_mtime:
                return
            with open(self.fault_control) as fh:
                spec = json.load(fh)
            rate, delay = float(spec.get("drop_rate", 0.0)), float(spec.get("delay_s", 0.0))
        except (OSError, ValueError, TypeError, AttributeError):
            return  # absent, or half written: the next read takes it
        self.fault_control_mtime = mtime
        if 0.0 <= rate < 1.0 and delay >= 0.0:
            self.drop_rate, self.delay_s = rate, delay

    def inject(self, msg: bytes, handler) -> None:  # noqa: ANN001
        """The transport's fault injector: drop or delay incoming protocol messages as configured."""
        if self.drop_rate and self.inject_rng.random() < self.drop_rate:
            self.injected += 1
            return
        if self.delay_s:
            if not self.delayed:
                self.delay_timer.reset()
            self.delayed.append((time.monotonic() + self.delay_s, handler, msg))
            return
        handler(msg)

    def deliver_delayed(self) -> None:
        now = time.monotonic()
        while self.delayed and self.delayed[0][0] <= now:
            _, handler, msg = self.delayed.popleft()
            handler(msg)
        if not self.delayed:
            self.delay_timer.cancel()

    def _outboxes(self) -> list[Outbox]:
        return [*self.request_out.values(), *self.reply_out.values(), *self.shield_out.values()]

    def check_ready(self) -> None:
        """Start barrier: every endpoint we created has matched its readers (writer-side view)."""
        if not self.context.ok():  # shutting down
            return
        short = [] if self.action_pub.get_subscription_count() >= 1 else [self.action_pub.topic_name]
        short += [box.publisher.topic_name for box in self._outboxes()
                  if box.publisher.get_subscription_count() < self.inbox_readers]
        if short:
            waited = time.monotonic() - self.ready_since
            if waited > READY_REPORT_S and not self.ready_reported:  # say once what a slow start waits for
                self.ready_reported = True
                self.get_logger().warning(f"after {waited:.0f}s {len(short)} writers still lack their readers "
                                          f"(first: {', '.join(short[:4])})")
            return
        self.ready_timer.cancel()
        self.ready_pub.publish(Bool(data=True))
        # Its time stamp marks one phase of the swarm's start.
        self.get_logger().info(f"endpoints matched ({time.process_time():.2f} s of CPU so far)")

    def on_monitor_hello(self, msg: String) -> None:
        if msg.data and msg.data != self.monitor_acked:
            self.monitor_hello, self.hello_matched = msg.data, {}
            self.monitor_timer.reset()

    def check_monitor_matched(self) -> None:
        """Ack the monitor's hello once each writer lists a reader of a monitor not acked before and has matched
        every reader listed (a killed monitor's readers stay listed, and matched, until its lease runs out)."""
        if not self.context.ok():
            return
        for box in self._outboxes():
            topic = box.publisher.topic_name
            if topic in self.hello_matched:  # matched at an earlier check
                continue
            listed = self.get_subscriptions_info_by_topic(topic)
            new = {bytes(e.endpoint_gid[:12]) for e in listed if e.node_name == MONITOR_NODE} - self.acked_monitors
            if not new or box.publisher.get_subscription_count() < len(listed):
                return
            self.hello_matched[topic] = new
        self.monitor_timer.cancel()
        self.acked_monitors.update(*self.hello_matched.values())
        self.monitor_acked = self.monitor_hello
        self.monitor_ack_pub.publish(String(data=self.monitor_hello))

    # --- step 1: observation -> propose -> round 1 ----------------------------------------------------
    def _stamp(self) -> bytes:
        """The encapsulation and Header (stamped now) that every message this agent sends starts with."""
        # The system clock, as the node's ROS clock is here (agents never use sim time), at a fraction of its cost.
        return wire.header(*divmod(time.time_ns(), 1_000_000_000))

    def on_observation(self, data: bytes) -> None:
        try:
            msg = wire.decode_observation(data)
        except wire.WireError as err:
            self.drops.drop("malformed-observation", str(err))
            return
        if msg.agent_id != self.agent_id:
            self.drops.drop("observation-for-other-agent", f"agent_id {msg.agent_id}")
            return
        if not wire.mac_ok(self.key, msg.signed, msg.mac):
            self.drops.drop(bad_mac_kind("observation", self.key), f"episode {msg.episode_id} step {msg.step}")
            return
        try:
            obs = msg.observation()
        except ValueError as err:
            self.drops.drop("malformed-observation", str(err))
            return
        if obs.episode_id != self.episode_id:
            # A new episode (ids are random, so never compared by size): fresh memory, and only the
            # early messages that belong to it survive.
            if self.episode_id is not None:
                self.get_logger().info(f"episode {obs.episode_id} starts: hidden state reset")
            self.episode_id = obs.episode_id
            self.hidden = torch.zeros_like(self.hidden)
            self.shield_memory = self._new_shield_memory()
            self._shield_goal = None
            self.shield_early = {k: v for k, v in self.shield_early.items() if k[0] == obs.episode_id}
            self.work, self.last_done_step = None, -1
            self.early = {k: v for k, v in self.early.items() if k[0] == obs.episode_id}
        current = self.work.obs.step if self.work is not None else self.last_done_step
        if obs.step <= current:
            self.drops.drop("stale-observation", f"episode {obs.episode_id} step {obs.step}")
            return
        key = (obs.episode_id, obs.step)
        started = time.monotonic()
        self.lost_peers = obs.lost_ids  # declared by the simulator: not waited for this step
        offsets = torch.from_numpy(obs.neighbor_offsets)
        e, request_mask = self.policy.propose(torch.from_numpy(obs.fov), self.one_hot[obs.previous_action + 1],
                                              offsets, self.hidden, self.comm_mode)
        ids = obs.neighbor_ids.tolist()
        scope = [j for j, r in zip(ids, request_mask.tolist(), strict=True) if r]
        neighbours = dict(zip(ids, map(tuple, obs.neighbor_offsets.tolist()), strict=True))
        self.work = StepWork(obs=obs, started=started, e=e, scope=scope, neighbours=neighbours)
        if neighbours:
            head, e_vec = self._stamp(), wire.f32_bytes(e.numpy())
            for j, (dx, dy) in neighbours.items():  # dx, dy: receiver - sender
                box = self._outbox(self.request_out, Request, request_topic, j)
                requested = j in scope
                box.publisher.publish(wire.encode_request(head, self.key, obs.episode_id, obs.step, self.agent_id, j,
                                                          requested, dx, dy, e_vec if requested else b""))
        self.wait_deadline = started + self.request_timeout
        for early in self.early.pop(key, []):
            (self.on_request if isinstance(early, wire.WireRequest) else self.on_reply)(early)
        self.early = {k: v for k, v in self.early.items() if k[0] == key[0] and k[1] > key[1]}
        self.shield_early = {k: v for k, v in self.shield_early.items() if k[0] == key[0] and k[1] >= key[1]}
        self._advance()

    # --- message intake --------------------------------------------------------------------------------
    def on_request_cdr(self, data: bytes) -> None:
        try:
            msg = wire.decode_request(data)
        except wire.WireError as err:
            self.drops.drop("malformed-request", str(err))
            return
        self.on_request(msg)

    def on_reply_cdr(self, data: bytes) -> None:
        try:
            msg = wire.decode_reply(data)
        except wire.WireError as err:
            self.drops.drop("malformed-reply", str(err))
            return
        self.on_reply(msg)

    def _admit(self, msg: ProtocolMessage, kind: str) -> StepWork | None:
        """The current step's work if `msg` belongs to it; buffers early messages; drops the rest."""
        if not wire.mac_ok(self.key, msg.signed, msg.mac):
            self.drops.drop(bad_mac_kind(kind, self.key), f"claims sender {msg.sender_id}, episode {msg.episode_id}")
            return None
        if msg.receiver_id != self.agent_id:
            self.drops.drop(f"{kind}-wrong-receiver", f"receiver {msg.receiver_id}")
            return None
        if self.num_agents and not 0 <= msg.sender_id < self.num_agents:
            self.drops.drop(f"{kind}-unknown-sender", f"sender {msg.sender_id}")
            return None
        key = (msg.episode_id, msg.step)
        work = self.work
        current = work.obs.step if work is not None else self.last_done_step
        if msg.episode_id != self.episode_id or msg.step > current:
            # A neighbour may be a step (or an episode) ahead of our own observation: keep a bounded buffer.
            if len(self.early) < 4 and sum(map(len, self.early.values())) < 1024:
                self.early.setdefault(key, []).append(msg)
            else:
                self.drops.drop(f"{kind}-too-early", f"episode {msg.episode_id} step {msg.step}")
            return None
        if work is None or msg.step != work.obs.step or work.phase is Phase.DONE:
            self.drops.drop(f"{kind}-stale", f"episode {msg.episode_id} step {msg.step}")
            return None
        if msg.sender_id not in work.neighbours:
            self.drops.drop(f"{kind}-not-a-neighbour", f"sender {msg.sender_id}")
            return None
        dx, dy = work.neighbours[msg.sender_id]
        if (msg.dx, msg.dy) != (-dx, -dy):
            self.drops.drop(f"{kind}-bad-offset", f"sender {msg.sender_id} says ({msg.dx}, {msg.dy})")
            return None
        return work

    @staticmethod
    def _valid_vector(msg: ProtocolMessage) -> np.ndarray | None:
        vec = msg.message
        if vec.size != MESSAGE_SIZE or not np.isfinite(vec).all():
            return None
        return vec

    def on_request(self, msg: wire.WireRequest) -> None:
        work = self._admit(msg, "request")
        if work is None:
            return
        if msg.sender_id in work.heard:
            self.drops.drop("request-duplicate", f"sender {msg.sender_id}")
            return
        if work.phase is not Phase.REQUESTS:
            self.drops.drop("request-late", f"sender {msg.sender_id} after the bounded wait")
            return
        if msg.requested:
            vec = self._valid_vector(msg)
            if vec is None:
                self.drops.drop("request-bad-vector", f"sender {msg.sender_id}, {len(msg.message)} values")
                return
            work.requests[msg.sender_id] = vec
        elif len(msg.message):
            self.drops.drop("request-bad-vector", f"decline from {msg.sender_id} carries a vector")
            return
        work.heard.add(msg.sender_id)
        self.seen_requesters.add(msg.sender_id)
        self._advance()

    def on_reply(self, msg: wire.WireReply) -> None:
        work = self._admit(msg, "reply")
        if work is None:
            return
        if msg.sender_id not in work.scope:
            self.drops.drop("reply-unrequested", f"sender {msg.sender_id}")
            return
        if msg.sender_id in work.replies:
            self.drops.drop("reply-duplicate", f"sender {msg.sender_id}")
            return
        vec = self._valid_vector(msg)
        if vec is None:
            self.drops.drop("reply-bad-vector", f"sender {msg.sender_id}, {len(msg.message)} values")
            return
        work.replies[msg.sender_id] = vec
        self.seen_repliers.add(msg.sender_id)
        self._advance()

    # --- steps 3 and 4 ------------------------------------------------------------------------------------
    def _offsets_to(self, work: StepWork, senders: list[int]) -> torch.Tensor:
        """Offsets self - sender, the form the attention takes."""
        off = [(-work.neighbours[j][0], -work.neighbours[j][1]) for j in senders]
        return torch.tensor(off, dtype=torch.long).reshape(-1, 2)

    def _stack(self, vectors: dict[int, np.ndarray], senders: list[int]) -> torch.Tensor:
        if not senders:
            return torch.zeros(0, MESSAGE_SIZE)
        return torch.from_numpy(np.stack([vectors[j] for j in senders]))

    def _advance(self, timed_out: bool = False) -> None:
        """Take the current step through as many phases as what has arrived allows; ``timed_out``: the
        current phase's bounded wait has ended."""
        work = self.work
        if work is None:
            return
        if work.phase is Phase.REQUESTS:
            if not self._end_request_round(work, timed_out):
                return
            timed_out = False  # the reply round's own wait starts now
        if work.phase is Phase.REPLIES:
            self._end_reply_round(work, timed_out)

    def _end_request_round(self, work: StepWork, timed_out: bool) -> bool:
        """Once every neighbour is heard (or the wait has ended): answer, reply to the requesters."""
        missing = set(work.neighbours) - work.heard - self.lost_peers
        if missing and not timed_out:
            return False
        work.timed_out |= missing | (set(work.neighbours) - work.heard)
        requesters = sorted(work.requests)  # ascending id, as the in-process rollout orders them
        work.e1 = self.policy.answer(work.e, self._stack(work.requests, requesters),
                                     self._offsets_to(work, requesters))
        if requesters:
            head, e1_vec = self._stamp(), wire.f32_bytes(work.e1.numpy())
            for j in requesters:
                box = self._outbox(self.reply_out, Reply, reply_topic, j)
                dx, dy = work.neighbours[j]  # receiver - sender
                box.publisher.publish(wire.encode_reply(head, self.key, work.obs.episode_id, work.obs.step,
                                                        self.agent_id, j, dx, dy, e1_vec))
        self.wait_deadline = time.monotonic() + self.reply_timeout
        work.phase = Phase.REPLIES
        return True

    def _end_reply_round(self, work: StepWork, timed_out: bool) -> None:
        """Once every requested neighbour has replied (or the wait has ended): decide, publish the action."""
        missing = [j for j in work.scope if j not in work.replies and j not in work.timed_out
                   and j not in self.lost_peers]
        if missing and not timed_out:
            return
        work.timed_out |= {j for j in work.scope if j not in work.replies}
        repliers = sorted(work.replies)
        action, q, hidden_next = self.policy.decide(work.e1, self._stack(work.replies, repliers),
                                                    self._offsets_to(work, repliers))
        self.hidden = hidden_next
        if self.distributed:
            work.proposed, work.q = int(action), q
            self._start_shield(work)
            return
        self._publish_action(work, int(action), q)

    def _publish_action(self, work: StepWork, action: int, q: torch.Tensor) -> None:
        self.wait_deadline = None
        work.phase = Phase.DONE
        self.last_done_step = work.obs.step
        shield = work.shield
        self.action_pub.publish(wire.encode_action(
            self._stamp(), self.key, work.obs.episode_id, work.obs.step, self.agent_id, action,
            wire.f32_bytes(q.numpy()), work.scope, sorted(work.timed_out), (time.monotonic() - work.started) * 1e3,
            work.proposed, shield.sent_messages if shield else 0, shield.sent_bytes if shield else 0,
            shield.last_round if shield else 0))
        if self.marker_pub is not None:
            self.marker_pub.publish(self._markers(work))

    # --- the distributed shield's rounds (dcc_core.planning.distributed_shield.ShieldAgent over the shield topic) ----
    def _new_shield_memory(self) -> ShieldMemory:
        c = self.shield_config
        return ShieldMemory(self.agent_id, c.shield_stall_steps, c.shield_rescue_after, c.shield_rescue_steps)

    def _start_shield(self, work: StepWork) -> None:
        obs, c = work.obs, self.shield_config
        cell, goal = (int(obs.cell[0]), int(obs.cell[1])), (int(obs.goal[0]), int(obs.goal[1]))
        if self._shield_goal is not None and goal != self._shield_goal:
            self.shield_memory.retarget()  # lifelong: a new goal in the Observation, as DistributedShield.retarget
        self._shield_goal = goal
        fov_cells = {j: (cell[0] + dx, cell[1] + dy) for j, (dx, dy) in work.neighbours.items()}
        fov_cells[self.agent_id] = cell
        peers = [j for j, (dx, dy) in work.neighbours.items() if abs(dx) + abs(dy) <= 2]
        work.shield = make_agent(self.shield_memory, cell, goal, obs.fov, work.q.numpy(), peers, fov_cells, False,
                                 c.shield_flood_rounds, c.shield_commit_depth, frozenset(self.lost_peers))
        work.phase = Phase.SHIELD
        self._enter_shield_round(work, 1)
        for msg in self.shield_early.pop((obs.episode_id, obs.step), []):
            self.on_shield(msg)
        self._advance_shield(work)

    def _send_shield(self, work: StepWork, rnd: int, items: list) -> None:
        if not items:
            return
        head, shield = self._stamp(), work.shield
        for j, payload in items:
            data = encode_payload(payload)
            shield.count_sent(rnd, payload)
            box = self._outbox(self.shield_out, ShieldMessage, shield_topic, j)
            box.publisher.publish(wire.encode_shield(head, self.key, work.obs.episode_id, work.obs.step,
                                                     self.agent_id, j, int(kind_of(payload)), rnd, data))

    def _enter_shield_round(self, work: StepWork, rnd: int) -> None:
        work.shield_round = rnd
        shield = work.shield
        if rnd <= shield.intent_round:
            self._send_shield(work, rnd, shield.outbox(rnd))
        self.wait_deadline = time.monotonic() + self.shield_config.shield_timeout_s
        later, work.shield_later = work.shield_later, []
        for msg in later:
            self.on_shield(msg)

    def _advance_shield(self, work: StepWork, timed_out: bool = False) -> None:
        """Take the shield through as many rounds as what has arrived allows; ``timed_out``: the current round's
        bounded wait has ended."""
        shield = work.shield
        while work.phase is Phase.SHIELD and work.shield_round <= shield.intent_round:
            if shield.expected(work.shield_round) and not timed_out:
                return
            timed_out = False
            shield.end_round(work.shield_round)
            self._enter_shield_round(work, work.shield_round + 1)
        if work.phase is not Phase.SHIELD:
            return
        if timed_out and not shield.settled:
            shield.give_up()  # the occupant's commit did not come: stay
        self._send_shield(work, shield.commit_round, shield.commits_due())
        if shield.settled:
            self._publish_action(work, step_action(shield.view.cell, shield.move), work.q)

    def on_shield_cdr(self, data: bytes) -> None:
        try:
            msg = wire.decode_shield(data)
        except wire.WireError as err:
            self.drops.drop("malformed-shield", str(err))
            return
        self.on_shield(msg)

    def on_shield(self, msg: wire.WireShield) -> None:
        if not wire.mac_ok(self.key, msg.signed, msg.mac):
            self.drops.drop(bad_mac_kind("shield", self.key),
                            f"claims sender {msg.sender_id}, episode {msg.episode_id}")
            return
        if msg.receiver_id != self.agent_id:
            self.drops.drop("shield-wrong-receiver", f"receiver {msg.receiver_id}")
            return
        work = self.work
        current = work.obs.step if work is not None else self.last_done_step
        if msg.episode_id != self.episode_id or msg.step > current or (
                work is not None and msg.step == current and work.phase in (Phase.REQUESTS, Phase.REPLIES)):
            key = (msg.episode_id, msg.step)  # a neighbour ahead of us: keep a bounded buffer
            if len(self.shield_early) < 4 and sum(map(len, self.shield_early.values())) < 1024:
                self.shield_early.setdefault(key, []).append(msg)
            else:
                self.drops.drop("shield-too-early", f"episode {msg.episode_id} step {msg.step}")
            return
        if work is None or msg.step != work.obs.step or work.phase is not Phase.SHIELD:
            self.drops.drop("shield-stale", f"episode {msg.episode_id} step {msg.step}")
            return
        if msg.sender_id not in work.neighbours:
            self.drops.drop("shield-not-a-neighbour", f"sender {msg.sender_id}")
            return
        if msg.round > work.shield_round and work.shield_round <= work.shield.intent_round:
            # A round ahead of ours (commits travel freely once our intent round is over).
            if len(work.shield_later) < 256:
                work.shield_later.append(msg)
            return
        try:
            payload = decode_payload(msg.kind, msg.data)
        except ValueError as err:
            self.drops.drop("shield-bad-payload", f"sender {msg.sender_id}: {err}")
            return
        if not work.shield.receive(msg.round, msg.sender_id, payload):
            self.drops.drop("shield-late-or-duplicate", f"sender {msg.sender_id}, round {msg.round}")
            return
        self.seen_shielders.add(msg.sender_id)
        self._advance_shield(work)

    def on_commanded(self, msg: PoseArray) -> None:
        """The conflict-resolved next cells of all robots: drive ours to the centre of its own."""
        if self.agent_id >= len(msg.poses):
            self.drops.drop("commanded-too-short", f"{len(msg.poses)} poses")
            return
        goal = PoseStamped(header=msg.header)
        goal.pose = msg.poses[self.agent_id]
        self.goal_pub.publish(goal)

    def on_wait_timeout(self) -> None:
        """The watchdog: end the current bounded wait once its deadline has passed, unless a neighbour it waits
        for has no proven channel to us yet (then on, until the connect bound)."""
        now = time.monotonic()
        if (self.wait_deadline is not None and now >= self.wait_deadline
                and self.work is not None and self.work.phase is not Phase.DONE):
            if now < self.work.started + self.connect_timeout and self._unconnected(self.work):
                if self.work.phase not in self.work.connect_waited:
                    self.work.connect_waited.add(self.work.phase)
                    self.connect_waits += 1
                return  # the watchdog looks again at its next tick
            self.wait_deadline = None
            if self.work.phase is Phase.SHIELD:
                self._advance_shield(self.work, timed_out=True)
            else:
                self._advance(timed_out=True)

    def _unconnected(self, work: StepWork) -> set[int]:
        """The neighbours this phase still waits for whose channel to this agent is not proven. (Not the ROS
        graph: there a peer's publisher shows up before discovery has matched it with this agent's reader.)"""
        if work.phase is Phase.REQUESTS:
            missing, seen = set(work.neighbours) - work.heard, self.seen_requesters
        elif work.phase is Phase.SHIELD:
            missing, seen = work.shield.expected(work.shield_round), self.seen_shielders
        else:
            missing, seen = {j for j in work.scope if j not in work.replies}, self.seen_repliers
        return missing - self.lost_peers - seen

    def _markers(self, work: StepWork) -> MarkerArray:
        """RViz: this agent and its request edges of the step, in the map frame (metres)."""
        res = self.resolution
        x, y = work.obs.cell

        def point(cx: int, cy: int) -> Point:
            px, py = cell_center((cx, cy), res)
            return Point(x=px, y=py, z=0.0)

        me = Marker(ns="agents", id=self.agent_id, type=Marker.SPHERE, action=Marker.ADD)
        me.header.frame_id = "map"
        me.pose.position = point(x, y)
        me.pose.orientation.w = 1.0
        me.scale.x = me.scale.y = me.scale.z = 0.8 * res
        me.color.r, me.color.g, me.color.b, me.color.a = 0.1, 0.4, 0.9, 1.0
        edges = Marker(ns="requests", id=self.agent_id, type=Marker.LINE_LIST, action=Marker.ADD)
        edges.header.frame_id = "map"
        edges.pose.orientation.w = 1.0
        edges.scale.x = 0.1 * res
        edges.color.r, edges.color.g, edges.color.b, edges.color.a = 0.95, 0.3, 0.1, 1.0
        for j in work.scope:
            dx, dy = work.neighbours[j]
            edges.points += [point(x, y), point(x + dx, y + dy)]
        return MarkerArray(markers=[me, edges])


def warm_up(policy, comm_mode: str, rounds: int = 3) -> None:  # noqa: ANN001
    """Run each policy function on dummy inputs of the usual sizes before the first real step.

    TorchScript profiles and optimises a function on its first calls (hundreds of ms on a loaded CPU);
    doing that here keeps it out of step 0's deadline. The outputs are discarded.
    """
    h = torch.zeros(int(policy.hidden_size))
    for _ in range(rounds):
        for k in range(5):
            offsets = torch.tensor([[1 + i % 3, -(i % 4)] for i in range(k)], dtype=torch.long).reshape(-1, 2)
            e, _ = policy.propose(torch.zeros(6, 9, 9), torch.zeros(NUM_ACTIONS), offsets, h, comm_mode)
            msgs = torch.zeros(k, MESSAGE_SIZE)
            e1 = policy.answer(e, msgs, offsets)
            policy.decide(e1, msgs, offsets)


# Policies loaded by `load_agent_policy`, by (real path, shared weights dir). The zygote fills it before it forks:
# each forked agent process then finds its policy here, loaded and warmed up, in pages shared with the others.
_loaded_policies: dict[tuple[str, str], object] = {}


def load_agent_policy(path: str, shared_weights_dir: str = "", comm_mode: str = ""):  # noqa: ANN201 - a policy
    """The policy an agent process runs: loaded from `path` (mapping one copy of the weights from
    `shared_weights_dir` if given) and warmed up in `comm_mode` (empty: the policy's own); once per process,
    so a process forked after the load (the zygote's) reuses it."""
    # One thread and deterministic kernels: bit-identical to the in-process per-agent rollout.
    configure_determinism(1)
    torch.set_grad_enabled(False)
    key = (os.path.realpath(path), shared_weights_dir)
    policy = _loaded_policies.get(key)
    if policy is None:
        policy = load_any_policy(path)
        if shared_weights_dir:
            policy.share_weights(shared_weights_dir)
        warm_up(policy, comm_mode or str(policy.comm_mode))
        _loaded_policies[key] = policy
    return policy


def main(argv: list[str] | None = None,
         make_policies: Callable[[str, list[int]], dict[int, object]] | None = None) -> int:
    """Host one or more agents: `dcc_agent --ros-args -p agent_ids:=0,1 -p policy:=models/dcc_policy.pt`.
    ``make_policies`` (benchmarks: `dcc_ros.bench.floor`): each agent's policy from the `policy` parameter and the
    ids, instead of the one policy file every agent shares."""

    def make_agents() -> tuple[list[AgentNode], str]:
        host = rclpy.create_node("dcc_agent_host", start_parameter_services=False, enable_rosout=False)
        # "3", "0,2,5", "4-7" or an integer array; dynamic typing since `-p agent_ids:=3` arrives as an integer.
        host.declare_parameter("agent_ids", "0", ParameterDescriptor(dynamic_typing=True))
        host.declare_parameter("policy", "")
        host.declare_parameter("precreate_publishers", True)
        host.declare_parameter("executor", "events")
        # Agent processes of one machine map one copy of the weights from a file here ("": private copies).
        host.declare_parameter("shared_weights_dir", "")
        config = declare_config(host, AgentConfig)
        g = host.get_parameter
        executor_kind = checked_executor_kind(str(g("executor").value))  # before the policy loads
        raw_ids = g("agent_ids").value
        ids = parse_agent_ids(",".join(map(str, raw_ids)) if isinstance(raw_ids, list | tuple) else str(raw_ids))
        policy_path = str(g("policy").value)
        if not policy_path:
            raise ValueError("parameter 'policy' (path of the TorchScript policy file) is required")
        if make_policies is not None:
            policies = make_policies(policy_path, ids)
        else:
            policy = load_agent_policy(policy_path, str(g("shared_weights_dir").value), str(g("comm_mode").value))
            policies = dict.fromkeys(ids, policy)
        nodes = [AgentNode(i, policies[i], config) for i in ids]
        num_agents = int(g("num_agents").value)
        if bool(g("precreate_publishers").value) and num_agents:
            # Endpoints exist before the first step, so discovery is done when the episode starts.
            for node in nodes:
                node.ensure_peer_publishers(range(num_agents))
        host.get_logger().info(f"agents {ids} ready ({nodes[0].comm_mode}, policy {policy_path}; "
                               f"{time.process_time():.2f} s of CPU so far)")
        return nodes, executor_kind

    def report(nodes: list[AgentNode]) -> None:
        for node in nodes:
            if node.drops.total():
                print(f"dcc_agent_{node.agent_id}: dropped {dict(node.drops.counts)}", file=sys.stderr)
            if node.connect_waits:
                print(f"dcc_agent_{node.agent_id}: {node.connect_waits} waits went on for a neighbour not yet "
                      "connected", file=sys.stderr)

    return run_nodes("dcc_agent", make_agents, argv, spin=lambda ex, _nodes: spin_while(ex, period_s=0.5),
                     close=report)


if __name__ == "__main__":
    sys.exit(main())


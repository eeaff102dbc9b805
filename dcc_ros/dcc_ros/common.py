"""Topic names, QoS profiles, message conversions and drop accounting shared by the dcc_ros nodes.

One place for each: every node names topics and chooses QoS through this module.
"""

from __future__ import annotations

import array
import cProfile
import hmac
import os
import struct
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
import rclpy
from dcc_msgs.msg import Observation
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from dcc_core.grid import FOV_RADIUS, OBS_SHAPE
from dcc_core.protocol import HIDDEN_SIZE

MESSAGE_SIZE = HIDDEN_SIZE  # a message is one hidden-state vector
FOV_LEN = int(np.prod(OBS_SHAPE))

# --- topics -------------------------------------------------------------------------------------
MAP_TOPIC = "/dcc/map"
STATUS_TOPIC = "/dcc/status"
POSES_TOPIC = "/dcc/poses"
GOALS_TOPIC = "/dcc/goals"
COMM_STATS_TOPIC = "/dcc/comm_stats"


def agent_ns(agent_id: int) -> str:
    return f"/agent_{agent_id}"


def observation_topic(agent_id: int) -> str:
    return f"{agent_ns(agent_id)}/dcc/observation"


def action_topic(agent_id: int) -> str:
    return f"{agent_ns(agent_id)}/dcc/action"


def request_topic(agent_id: int) -> str:
    """The inbox of round 1: only `agent_id` subscribes to it."""
    return f"{agent_ns(agent_id)}/dcc/request"


def reply_topic(agent_id: int) -> str:
    """The inbox of round 2: only `agent_id` subscribes to it."""
    return f"{agent_ns(agent_id)}/dcc/reply"


def ready_topic(agent_id: int) -> str:
    """std_msgs/Bool, latched: true once every endpoint of the agent is matched (the start barrier)."""
    return f"{agent_ns(agent_id)}/dcc/ready"


def markers_topic(agent_id: int) -> str:
    return f"{agent_ns(agent_id)}/dcc/markers"


def goal_pose_topic(agent_id: int) -> str:
    return f"{agent_ns(agent_id)}/goal_pose"


def robot_pose_topic(agent_id: int) -> str:
    return f"{agent_ns(agent_id)}/pose"


# --- QoS ----------------------------------------------------------------------------------------
# Latched state (map, status, the current observation): a node that (re)joins late gets the latest one.
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Protocol inboxes: reliable, and transient local so that a request sent on a freshly created publisher
# before discovery matched it is still delivered on match. Readers keep a deep queue: a burst of junk
# from another writer (a flood, a fuzzer) must not push a genuine message out before it is taken.
READER_DEPTH = 1000
INBOX_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=READER_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Readers of latched topics (observations): late joiners still get the latest, floods do not displace it.
LATCHED_READER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Protocol writers keep one sample per step of a whole 40x40 episode (256 steps): a reader matched late (the
# monitor, when a 64-agent swarm creates its publishers mid-episode and discovery takes many steps) still
# receives every message the writer sent.
WRITER_DEPTH = 256
WRITER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=WRITER_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
BEST_EFFORT_INBOX_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=READER_DEPTH,
                                   reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)
BEST_EFFORT_WRITER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=16,
                                    reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)
EVENT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)


def inbox_qos(best_effort: bool) -> QoSProfile:
    return BEST_EFFORT_INBOX_QOS if best_effort else INBOX_QOS


def writer_qos(best_effort: bool) -> QoSProfile:
    return BEST_EFFORT_WRITER_QOS if best_effort else WRITER_QOS


# --- conversions --------------------------------------------------------------------------------
def float_array(values: np.ndarray) -> array.array:
    """A float32 vector in the form rclpy copies fastest into a float32[] field."""
    return array.array("f", np.ascontiguousarray(values, dtype=np.float32).tobytes())


def vector_of(field: array.array | list[float]) -> np.ndarray:
    if isinstance(field, array.array):
        return np.frombuffer(field, dtype=np.float32)
    return np.asarray(field, dtype=np.float32)


@dataclass
class AgentObservation:
    """The decoded content of one Observation message."""

    episode_id: int
    step: int
    agent_id: int
    fov: np.ndarray  # (6, 9, 9) float32
    cell: tuple[int, int]
    goal: tuple[int, int]
    previous_action: int
    neighbor_ids: np.ndarray  # (k,) int64, ascending
    neighbor_offsets: np.ndarray  # (k, 2) int64, neighbour - self
    lost_ids: frozenset[int] = frozenset()  # agents declared lost: not waited for


def encode_observation(episode_id: int, step: int, agent_id: int, fov: np.ndarray, cell: np.ndarray,
                       goal: np.ndarray, previous_action: int, neighbor_ids: np.ndarray,
                       neighbor_offsets: np.ndarray, lost_ids: Iterable[int] = ()) -> Observation:
    msg = Observation()
    msg.episode_id, msg.step, msg.agent_id = int(episode_id), int(step), int(agent_id)
    msg.fov = array.array("B", np.ascontiguousarray(fov, dtype=np.uint8).tobytes())
    msg.cell_x, msg.cell_y = int(cell[0]), int(cell[1])
    msg.goal_x, msg.goal_y = int(goal[0]), int(goal[1])
    msg.previous_action = int(previous_action)
    msg.neighbor_ids = array.array("H", np.asarray(neighbor_ids, dtype=np.uint16).tobytes())
    off = np.asarray(neighbor_offsets, dtype=np.int8).reshape(-1, 2)
    msg.neighbor_dx = array.array("b", off[:, 0].tobytes())
    msg.neighbor_dy = array.array("b", off[:, 1].tobytes())
    msg.lost_ids = array.array("H", sorted(int(i) for i in lost_ids))
    return msg


def decode_observation(msg: Observation) -> AgentObservation:
    """Decode and validate; raises ValueError naming the problem."""
    fov = np.frombuffer(bytes(msg.fov), dtype=np.uint8)
    if fov.size != FOV_LEN:
        raise ValueError(f"fov has {fov.size} values, expected {FOV_LEN}")
    if fov.max(initial=0) > 1:
        raise ValueError("fov holds values other than 0/1")
    ids = np.asarray(msg.neighbor_ids, dtype=np.int64)
    dx = np.asarray(msg.neighbor_dx, dtype=np.int64)
    dy = np.asarray(msg.neighbor_dy, dtype=np.int64)
    if not (len(ids) == len(dx) == len(dy)):
        raise ValueError("neighbor_ids/dx/dy lengths differ")
    if len(ids) and (np.abs(dx).max() > FOV_RADIUS or np.abs(dy).max() > FOV_RADIUS):
        raise ValueError("a neighbour offset lies outside the field of view")
    if len(ids) > 1 and np.any(np.diff(ids) <= 0):
        raise ValueError("neighbor_ids are not strictly ascending")
    if not -1 <= msg.previous_action <= 4:
        raise ValueError(f"previous_action {msg.previous_action} out of range")
    return AgentObservation(
        episode_id=msg.episode_id, step=msg.step, agent_id=msg.agent_id,
        fov=fov.reshape(OBS_SHAPE).astype(np.float32), cell=(msg.cell_x, msg.cell_y),
        goal=(msg.goal_x, msg.goal_y), previous_action=msg.previous_action,
        neighbor_ids=ids, neighbor_offsets=np.stack([dx, dy], axis=1) if len(ids) else np.zeros((0, 2), np.int64),
        lost_ids=frozenset(msg.lost_ids))


class DropCounter:
    """Counts dropped messages by kind and logs each kind once (then only the count grows)."""

    def __init__(self, logger) -> None:  # noqa: ANN001 - an rclpy RcutilsLogger
        self.counts: Counter[str] = Counter()
        self._logger = logger

    def drop(self, kind: str, detail: str) -> None:
        self.counts[kind] += 1
        if self.counts[kind] == 1:
            self._logger.warning(f"dropping {kind} message ({detail}); further drops of this kind are counted")

    def total(self) -> int:
        return sum(self.counts.values())


# --- grid cells <-> metric poses (the OccupancyGrid's convention) ------------------------------------
COMMANDED_TOPIC = "/dcc/commanded"


def cell_center(cell: tuple[int, int] | np.ndarray, resolution: float, origin: tuple[float, float] = (0.0, 0.0)
                ) -> tuple[float, float]:
    """Cell (x, y) = (row, column) -> metric (X, Y) of its centre: X runs along columns, Y along rows."""
    return (origin[0] + (float(cell[1]) + 0.5) * resolution, origin[1] + (float(cell[0]) + 0.5) * resolution)


def point_to_cell(px: float, py: float, resolution: float, origin: tuple[float, float] = (0.0, 0.0)
                  ) -> tuple[int, int]:
    """Metric (X, Y) -> the cell (row, column) that contains it."""
    return (int(np.floor((py - origin[1]) / resolution)), int(np.floor((px - origin[0]) / resolution)))


# --- message authentication ----------------------------------------------------------------------------
# Without DDS security (SROS2), nothing binds a message to the process that published it. The swarm
# therefore signs every protocol message with an HMAC under a key shared by its members (DCC_SWARM_KEY,
# hex; dcc-swarm makes a fresh one per run): software on the same network without the key cannot
# inject, spoof or alter messages. It does not stop a member from impersonating another; SROS2 does.
SWARM_KEY_ENV = "DCC_SWARM_KEY"
MAC_SIZE = 16


def swarm_key() -> bytes | None:
    text = os.environ.get(SWARM_KEY_ENV, "")
    if not text:
        return None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ValueError(f"{SWARM_KEY_ENV} must be a hex string") from None
    if len(key) < 16:
        raise ValueError(f"{SWARM_KEY_ENV} must hold at least 16 bytes (32 hex digits)")
    return key


def _fields(kind: str, msg) -> bytes:  # noqa: ANN001 - any of the four protocol messages
    if kind == "request":
        head = struct.pack("<IIHH?bb", msg.episode_id, msg.step, msg.sender_id, msg.receiver_id, msg.requested,
                           msg.dx, msg.dy)
        return b"Q" + head + np.asarray(msg.message, dtype=np.float32).tobytes()
    if kind == "reply":
        head = struct.pack("<IIHHbb", msg.episode_id, msg.step, msg.sender_id, msg.receiver_id, msg.dx, msg.dy)
        return b"R" + head + np.asarray(msg.message, dtype=np.float32).tobytes()
    if kind == "action":
        head = struct.pack("<IIHB", msg.episode_id, msg.step, msg.agent_id, msg.action)
        return (b"A" + head + np.asarray(msg.q_values, dtype=np.float32).tobytes()
                + np.asarray(msg.requested_ids, dtype=np.uint16).tobytes())
    head = struct.pack("<IIHiiiib", msg.episode_id, msg.step, msg.agent_id, msg.cell_x, msg.cell_y, msg.goal_x,
                       msg.goal_y, msg.previous_action)
    return (b"O" + head + bytes(msg.fov) + np.asarray(msg.neighbor_ids, dtype=np.uint16).tobytes()
            + np.asarray(msg.neighbor_dx, dtype=np.int8).tobytes()
            + np.asarray(msg.neighbor_dy, dtype=np.int8).tobytes()
            + b"L" + np.asarray(msg.lost_ids, dtype=np.uint16).tobytes())


def sign(key: bytes | None, kind: str, msg) -> None:  # noqa: ANN001
    """Set msg.mac (kind: observation, request, reply, action); no-op without a key."""
    if key is not None:
        msg.mac = array.array("B", hmac.digest(key, _fields(kind, msg), "sha256")[:MAC_SIZE])


def verify(key: bytes | None, kind: str, msg) -> bool:  # noqa: ANN001
    """True when authentication is off, or the MAC matches."""
    if key is None:
        return True
    try:
        expected = hmac.digest(key, _fields(kind, msg), "sha256")[:MAC_SIZE]
    except (struct.error, ValueError, TypeError):
        return False
    return hmac.compare_digest(bytes(msg.mac), expected)


# --- node entry points ------------------------------------------------------------------------------
EXECUTORS = ("events", "single")


def make_executor(kind: str) -> Executor:
    """The executor every dcc_ros process spins.

    "events" (default): rclpy's C++ EventsExecutor, which dispatches each message or timer event straight
    to its callback; measured here it costs the agents about 40 % less CPU per step than "single", rclpy's
    SingleThreadedExecutor, which rebuilds its wait set in Python on every wake-up.
    """
    if kind == "events":
        from rclpy.experimental.events_executor import EventsExecutor

        return EventsExecutor()
    if kind == "single":
        return SingleThreadedExecutor()
    raise ValueError(f"executor must be one of {', '.join(EXECUTORS)}, got {kind!r}")


# Set to a folder, every dcc_ros process writes a cProfile of its spin there (`python -m pstats FILE`).
PROFILE_ENV = "DCC_PROFILE_DIR"


def spin_while(executor: Executor, keep_going: Callable[[], bool] = lambda: True, period_s: float = 0.1) -> None:
    """Spin until shutdown (Ctrl-C, SIGTERM) or until `keep_going()` is false.

    A loop of bounded `spin_once` calls rather than `spin()`: the EventsExecutor's `spin()` of rclpy 7.1 does not
    return after a shutdown from a signal handler (it busy-loops), `spin_once` does.
    """
    profile_dir = os.environ.get(PROFILE_ENV, "")
    profiler = cProfile.Profile(time.thread_time) if profile_dir else None  # CPU time of this thread
    if profiler is not None:
        profiler.enable()
    try:
        while rclpy.ok() and keep_going():
            executor.spin_once(timeout_sec=period_s)
    finally:
        if profiler is not None:
            profiler.disable()
            os.makedirs(profile_dir, exist_ok=True)
            stem = os.path.join(profile_dir, f"{os.path.basename(sys.argv[0])}_{os.getpid()}")
            part = 0
            while os.path.exists(f"{stem}_{part}.prof"):  # a process may spin more than once
                part += 1
            profiler.dump_stats(f"{stem}_{part}.prof")


def run_node(prog: str, make_node: Callable[[], Node], argv: list[str] | None = None,
             spin: Callable[[Executor, Node], None] = lambda ex, _node: spin_while(ex),
             close: Callable[[Node], None] | None = None) -> int:
    """The shared `main` of the dcc_ros nodes: a node that refuses its parameters exits 2 with one line
    on stderr; Ctrl-C / SIGTERM end the spin; `close` always runs (files flushed, records written).
    Every node takes the `executor` parameter (see `make_executor`); a node's `exit_code` attribute, if it
    has one, is the process's exit status."""
    rclpy.init(args=argv)
    try:
        node = make_node()
        executor = make_executor(str(node.declare_parameter("executor", "events").value))
    except (ValueError, OSError) as err:
        print(f"{prog}: {err}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    executor.add_node(node)
    try:
        spin(executor, node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if close is not None:
            close(node)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return int(getattr(node, "exit_code", 0))

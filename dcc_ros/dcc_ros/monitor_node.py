"""`dcc_monitor`: counts the swarm's communication on the protocol topics themselves.

Subscribes (raw CDR, so bytes are the bytes on the wire) to every agent's request, reply and shield inbox
and to the episode status. Per step it counts requests (a Request carrying a message), declines, replies,
messages and bytes (DCC's two rounds), and the distributed shield's messages and bytes apart, writes one
JSON line per step (`comm_steps.jsonl`, flushed per line) and publishes
dcc_msgs/CommStats; at the end it writes `comm_pairs.csv` (per agent pair) and `monitor_summary.json`.
With `bag_path` it also records the protocol topics to a rosbag2 (pure-Python `rosbags` writer) that
`ros2 bag info/play` and Foxglove read: MCAP, as Jazzy's rosbag2 stores by default, or sqlite3
(`bag_storage`).
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path

from dcc_msgs.msg import CommStats, EpisodeStatus, Reply, Request, ShieldMessage
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from std_msgs.msg import Bool, String

from . import wire
from .auth import bad_mac_kind, swarm_key
from .params import declare_config
from .qos import EVENT_QOS, LATCHED_QOS, inbox_qos
from .runtime import run_node
from .topics import (
    COMM_STATS_TOPIC,
    MONITOR_HELLO_TOPIC,
    MONITOR_NODE,
    MONITOR_READY_TOPIC,
    STATUS_TOPIC,
    monitor_ack_topic,
    reply_topic,
    request_topic,
    shield_topic,
)

DRAIN_SETTLE_S = 0.5  # an ended episode closes when its requests are all counted and this long passed quietly,
DRAIN_QUIET_S = 2.0  # or after this long without one of its messages,
DRAIN_MAX_S = 60.0  # or, at the latest, this long after the episode ended
READY_QUIET_S = 1.0  # ready: every inbox writer matched and their history taken (this long without a message),
READY_MAX_S = 60.0  # or, at the latest, this long after start-up (with a warning naming what is unmatched)


@dataclass
class StepCounts:
    episode: int
    step: int
    requests: int = 0
    declines: int = 0
    replies: int = 0
    messages: int = 0
    bytes: int = 0
    shield_messages: int = 0
    shield_bytes: int = 0
    pairs: list[list[int]] = field(default_factory=list)
    late: bool = False


def msg_definitions_dir() -> Path:
    """The installed dcc_msgs .msg files: via the ament index when ROS is sourced, else the venv prefix."""
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("dcc_msgs")) / "msg"
    except (LookupError, OSError):  # no AMENT_PREFIX_PATH (PyPI wheels): look in the venv
        return Path(sys.prefix) / "share" / "dcc_msgs" / "msg"


BAG_STORAGES = ("mcap", "sqlite3")
WIRE_DECODERS = {Request: wire.decode_request, Reply: wire.decode_reply, ShieldMessage: wire.decode_shield}


class BagRecorder:
    """Writes raw CDR messages to a rosbag2 (MCAP or sqlite3) with the dcc_msgs definitions embedded."""

    def __init__(self, path: Path, topics: list[tuple[str, str]], storage: str = "mcap") -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        store = get_typestore(Stores.ROS2_JAZZY)
        share = msg_definitions_dir()
        for name in ("Request", "Reply", "EpisodeStatus"):
            store.register(get_types_from_msg((share / f"{name}.msg").read_text(), f"dcc_msgs/msg/{name}"))
        if storage not in BAG_STORAGES:
            raise ValueError(f"bag_storage must be one of {', '.join(BAG_STORAGES)}, got {storage!r}")
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self.writer = Writer(path, version=8, storage_plugin=plugin)  # version 8: Jazzy's metadata
        self.writer.open()
        self.connections = {topic: self.writer.add_connection(topic, msgtype, typestore=store)
                            for topic, msgtype in topics}

    def write(self, topic: str, data: bytes) -> None:
        self.writer.write(self.connections[topic], time.time_ns(), data)

    def close(self) -> None:
        self.writer.close()


@dataclass
class MonitorConfig:
    """The monitor's ROS parameters (defaults: the `dcc_monitor` section of config/swarm.yaml)."""

    num_agents: int = 8
    out_dir: str = ""  # empty: count and publish CommStats, write no files
    bag_path: str = ""
    bag_storage: str = "mcap"  # mcap (Jazzy's default) or sqlite3
    best_effort: bool = False
    # Writers each agent's inbox has when every agent is up (dcc-swarm: the other agents, when they create their
    # publishers ahead); the monitor reports ready only once it matched that many (and all the graph lists).
    inbox_writers: int = 0


class MonitorNode(Node):
    def __init__(self) -> None:
        super().__init__(MONITOR_NODE)
        c = declare_config(self, MonitorConfig)
        n = c.num_agents
        self.out_dir = Path(c.out_dir) if c.out_dir else None
        best_effort = c.best_effort
        if n < 1:
            raise ValueError(f"num_agents must be >= 1, got {n}")
        self.steps: dict[tuple[int, int], StepCounts] = {}
        self.pair_counts: dict[tuple[int, int], Counter[str]] = defaultdict(Counter)
        self.totals: Counter[str] = Counter()
        self.episodes: dict[int, Counter[str]] = defaultdict(Counter)
        self.malformed = 0
        self.rejected: Counter[str] = Counter()  # forged (bad MAC) or duplicated deliveries, not counted
        self.key = swarm_key()
        self.seen: set[tuple] = set()
        self.flushed: dict[int, int] = {}  # episode -> last step written out
        self.closed_episodes: set[int] = set()
        self.draining: dict[int, tuple[int, float]] = {}  # episode -> (requests the sim reported, since)
        self.last_message: dict[int, float] = {}  # episode -> when its last protocol message arrived
        self.steps_file = None
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            self.steps_file = (self.out_dir / "comm_steps.jsonl").open("a", buffering=1)
        bag = c.bag_path
        topics = [(request_topic(i), "dcc_msgs/msg/Request") for i in range(n)]
        topics += [(reply_topic(i), "dcc_msgs/msg/Reply") for i in range(n)]
        storage = c.bag_storage
        self.bag = (BagRecorder(Path(bag), topics + [(STATUS_TOPIC, "dcc_msgs/msg/EpisodeStatus")], storage)
                    if bag else None)
        qos = inbox_qos(best_effort)
        self.inbox_subs = []
        for i in range(n):
            req_t, rep_t = request_topic(i), reply_topic(i)
            self.inbox_subs += [
                self.create_subscription(Request, req_t, lambda d, t=req_t: self.on_request(t, d), qos, raw=True),
                self.create_subscription(Reply, rep_t, lambda d, t=rep_t: self.on_reply(t, d), qos, raw=True),
                self.create_subscription(ShieldMessage, shield_topic(i), self.on_shield, qos, raw=True)]
        self.create_subscription(EpisodeStatus, STATUS_TOPIC, self.on_status, LATCHED_QOS, raw=True)
        self.stats_pub = self.create_publisher(CommStats, COMM_STATS_TOPIC, EVENT_QOS)
        self.create_timer(0.1, self.check_drains)
        # The start barrier's last piece (the simulator's wait_for_monitor): false until every inbox writer is
        # matched and the history they replay (transient local: earlier episodes, after a restart) is taken, so
        # the first episode's messages are never queued behind it. Messages taken before then are not counted.
        self.inbox_writers = c.inbox_writers
        self.is_ready = False
        self.started = time.monotonic()
        self.last_arrival = self.started
        self.matched_writers = 0
        self.listed_writers, self.graph_changed = 0, self.started
        self.joined_running = False  # the status says an episode runs: the swarm will not go quiet for us
        self.ready_pub = self.create_publisher(Bool, MONITOR_READY_TOPIC, LATCHED_QOS)
        self.ready_pub.publish(Bool(data=False))
        # Matched on this side is not matched on the writers' side, and a writer sends a reader it matches late only
        # its last few samples: each agent acks this run's hello once its writers have matched our readers.
        self.hello = f"{os.getpid()}-{time.time_ns()}"
        self.num_agents, self.acks = n, {}  # agent -> the hello it acked last
        for i in range(n):
            self.create_subscription(String, monitor_ack_topic(i), lambda m, i=i: self.acks.__setitem__(i, m.data),
                                     LATCHED_QOS)
        self.hello_pub = self.create_publisher(String, MONITOR_HELLO_TOPIC, LATCHED_QOS)
        self.hello_pub.publish(String(data=self.hello))
        self.ready_timer = self.create_timer(0.2, self.check_ready)

    def check_ready(self) -> None:
        now = time.monotonic()
        # One pass over the inboxes: those with fewer matched writers than expected or than the graph lists.
        # An inbox whose agent's own reader is not discovered yet belongs to a participant discovery has not
        # brought in: its writers to the other inboxes are not listed yet either (a restarted monitor at 64 agents
        # lists them over minutes), so "all listed writers matched" would hold too early.
        matched, listed, missing = 0, 0, []
        for sub in self.inbox_subs:
            count = sub.get_publisher_count()
            matched += count
            shield = sub.topic_name.endswith("/shield")
            expected = self.inbox_writers if not shield else 0
            writers = self.count_publishers(sub.topic_name)
            listed += writers
            if count < max(expected, writers) or (not shield and self.count_subscribers(sub.topic_name) < 2):
                missing.append(sub.topic_name)
        if matched != self.matched_writers:  # a writer matched just now replays its history next: wait for it
            self.matched_writers, self.last_arrival = matched, now
        if listed != self.listed_writers:  # discovery still brings in endpoints
            self.listed_writers, self.graph_changed = listed, now
        settled = (self.joined_running or now - self.last_arrival >= READY_QUIET_S) and (
            now - self.graph_changed >= READY_QUIET_S)
        unacked = [i for i in range(self.num_agents) if self.acks.get(i) != self.hello]
        if (missing or unacked or not settled) and now - self.started < READY_MAX_S:
            return
        if missing:
            self.get_logger().warning(f"ready after {READY_MAX_S:.0f}s with {len(missing)} inboxes not fully "
                                      f"matched (first: {missing[0]}); their earlier messages may be missed")
        if unacked:
            self.get_logger().warning(f"ready after {READY_MAX_S:.0f}s without the ack of agents {unacked}: their "
                                      "writers may not have matched this monitor, and their earlier messages may be "
                                      "missed")
        self.ready_timer.cancel()
        self.is_ready = True
        self.ready_pub.publish(Bool(data=True))
        self.get_logger().info(f"ready after {now - self.started:.1f}s, acked by {self.num_agents - len(unacked)} of "
                               f"{self.num_agents} agents: counting from here on "
                               f"({self.rejected['before-ready']} earlier messages not counted)")

    def _counts(self, episode: int, step: int) -> StepCounts:
        key = (episode, step)
        if key not in self.steps:
            # A message of a step already written out: a writer created mid-episode is matched late and
            # delivers its history then. It is genuine traffic, so it is counted, in a "late" line.
            late = step <= self.flushed.get(episode, -1)
            self.steps[key] = StepCounts(episode, step, late=late)
        return self.steps[key]

    def _decode(self, topic: str, data: bytes, msg_type: type) -> object | None:
        if self.bag is not None:
            self.bag.write(topic, data)
        try:
            if msg_type in WIRE_DECODERS:  # straight from the CDR: the monitor takes every protocol message
                return WIRE_DECODERS[msg_type](data)
            return deserialize_message(data, msg_type)
        except Exception:  # noqa: BLE001 - any undecodable payload is just counted
            self.malformed += 1
            return None

    def _before_ready(self) -> bool:
        """Arrivals before ready are history replayed to a new reader: not counted, decoded or recorded."""
        if self.is_ready:
            return False
        self.last_arrival = time.monotonic()
        self.rejected["before-ready"] += 1
        return True

    def _genuine(self, kind: str, msg) -> bool:  # noqa: ANN001
        """Signed by a swarm member, not a repeated delivery, and sent for an episode the monitor counts."""
        if not wire.mac_ok(self.key, msg.signed, msg.mac):
            self.rejected[bad_mac_kind(kind, self.key)] += 1
            return False
        if msg.episode_id in self.closed_episodes:
            self.rejected[f"{kind}-after-its-episode-closed"] += 1
            return False
        self.last_message[msg.episode_id] = time.monotonic()
        # A shield message is one of several per pair and step: its round and kind tell them apart.
        ident = (kind, msg.episode_id, msg.step, msg.sender_id, msg.receiver_id, getattr(msg, "round", 0),
                 getattr(msg, "kind", 0))
        if ident in self.seen:
            self.rejected[f"{kind}-duplicate"] += 1
            return False
        self.seen.add(ident)
        return True

    def on_request(self, topic: str, data: bytes) -> None:
        msg = self._intake(topic, data, Request, "request")
        if msg is None:
            return
        c, pair = self._counts(msg.episode_id, msg.step), self.pair_counts[(msg.sender_id, msg.receiver_id)]
        if msg.requested:
            c.requests += 1
            c.pairs.append([msg.sender_id, msg.receiver_id])
            pair["requests"] += 1
        else:
            c.declines += 1
            pair["declines"] += 1

    def on_reply(self, topic: str, data: bytes) -> None:
        msg = self._intake(topic, data, Reply, "reply")
        if msg is not None:
            self._counts(msg.episode_id, msg.step).replies += 1
            self.pair_counts[(msg.receiver_id, msg.sender_id)]["replies"] += 1  # keyed (requester, receiver)

    def on_shield(self, data: bytes) -> None:
        """The distributed shield's messages: counted apart from DCC's request and reply rounds."""
        if self._before_ready():
            return
        try:
            msg = wire.decode_shield(data)
        except wire.WireError:
            self.malformed += 1
            return
        if self._genuine("shield", msg):
            c = self._counts(msg.episode_id, msg.step)
            c.shield_messages += 1
            c.shield_bytes += len(data)

    def _intake(self, topic: str, data: bytes, msg_type: type, kind: str):  # noqa: ANN202
        """Decode a protocol message; if it is genuine, count its bytes (per step and per pair) and return it."""
        if self._before_ready():
            return None
        msg = self._decode(topic, data, msg_type)
        if msg is None or not self._genuine(kind, msg):
            return None
        c = self._counts(msg.episode_id, msg.step)
        c.messages += 1
        c.bytes += len(data)
        requester, receiver = (msg.sender_id, msg.receiver_id) if kind == "request" else (msg.receiver_id,
                                                                                        msg.sender_id)
        self.pair_counts[(requester, receiver)]["bytes"] += len(data)
        return msg

    def on_status(self, data: bytes) -> None:
        msg = self._decode(STATUS_TOPIC, data, EpisodeStatus)
        if msg is None:
            return
        self.joined_running |= not self.is_ready and msg.state == EpisodeStatus.RUNNING
        if msg.state in (EpisodeStatus.SUCCEEDED, EpisodeStatus.TIMED_OUT, EpisodeStatus.ABORTED):
            # The last messages travel on other topics, and on a loaded machine the monitor may lag far
            # behind: drain until the requests the agents reported have all been counted, or traffic stops.
            if msg.episode_id not in self.closed_episodes and msg.episode_id not in self.draining:
                self.draining[msg.episode_id] = (int(msg.episode_requests), time.monotonic())
        else:
            # Status of step s follows every message of step s-1; keep slack for ordering across topics and
            # for writers created mid-episode, whose history arrives when discovery matches them.
            self.flush(lambda key: key[0] == msg.episode_id and key[1] < int(msg.step) - 3)

    def _counted_requests(self, episode: int) -> int:
        return self.episodes[episode]["requests"] + sum(c.requests for k, c in self.steps.items() if k[0] == episode)

    def check_drains(self) -> None:
        now = time.monotonic()
        for episode, (reported, since) in list(self.draining.items()):
            silent_s = now - max(since, self.last_message.get(episode, since))
            counted = self._counted_requests(episode) >= reported  # declines have no count to wait for: a pause
            if (counted and silent_s > DRAIN_SETTLE_S) or silent_s > DRAIN_QUIET_S or now - since > DRAIN_MAX_S:
                del self.draining[episode]
                self.flush(lambda key, ep=episode: key[0] == ep)
                self.closed_episodes.add(episode)
                self.seen = {k for k in self.seen if k[1] != episode}
                self.write_summary()

    def flush(self, selected=lambda key: True) -> None:  # noqa: ANN001
        for key in sorted(k for k in self.steps if selected(k)):
            c = self.steps.pop(key)
            c.pairs.sort()
            ep = self.episodes[c.episode]
            for name in ("requests", "declines", "replies", "messages", "bytes", "shield_messages", "shield_bytes"):
                value = getattr(c, name)
                self.totals[name] += value
                ep[name] += value
            ep["steps_seen"] += not c.late
            if self.steps_file is not None:
                self.steps_file.write(json.dumps(asdict(c)) + "\n")
            self.flushed[c.episode] = max(self.flushed.get(c.episode, -1), c.step)
            out = CommStats(episode_id=c.episode, step=c.step, requests=c.requests, declines=c.declines,
                            replies=c.replies, messages=c.messages, bytes=c.bytes)
            out.requester_ids = [p[0] for p in c.pairs]
            out.receiver_ids = [p[1] for p in c.pairs]
            if self.context.ok():  # the last flush, after Ctrl-C shut the context down, only writes the files
                self.stats_pub.publish(out)

    def write_summary(self) -> None:
        """monitor_summary.json: totals, per-episode counts, and which episodes are closed (fully counted)."""
        if self.out_dir is None:
            return
        summary = {"totals": dict(self.totals), "malformed": self.malformed, "rejected": dict(self.rejected),
                   "episodes": {str(k): dict(v) for k, v in self.episodes.items()},
                   "closed_episodes": sorted(self.closed_episodes)}
        tmp = self.out_dir / "monitor_summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=2))
        tmp.replace(self.out_dir / "monitor_summary.json")  # readers never see half a file

    def close(self) -> None:
        self.flush()
        if self.steps_file is not None:
            self.steps_file.close()
        if self.bag is not None:
            self.bag.close()
        if self.out_dir is None:
            return
        with (self.out_dir / "comm_pairs.csv").open("w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(["requester", "receiver", "requests", "declines", "replies", "bytes"])
            for (i, j), c in sorted(self.pair_counts.items()):
                writer.writerow([i, j, c["requests"], c["declines"], c["replies"], c["bytes"]])
        self.write_summary()


def main(argv: list[str] | None = None) -> int:
    return run_node("dcc_monitor", MonitorNode, argv, close=MonitorNode.close)


if __name__ == "__main__":
    sys.exit(main())

"""QoS profiles of the swarm: every node chooses its QoS through this module."""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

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
# Writers keep a short history, transient local: a reader matched late (a 64-agent swarm creates its publishers to
# new neighbours mid-episode; a restarted monitor's readers reach 64 busy agents over seconds) still receives what
# was sent before the match. The history is allocated as it fills and kept, per writer (~55 KiB for each writer an
# agent first uses, a third of it the history: `scripts/channel_memory.py`). 32 samples cover a request or reply
# writer's last 32 steps: at 64 agents, 8 did not cover a restarted monitor matched by some writers 16-24 steps
# after it had reported ready (docs/experiments.md).
WRITER_DEPTH = 32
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

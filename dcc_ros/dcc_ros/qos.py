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
# new neighbours mid-episode; discovery takes a few steps) still receives what was sent before the match. The
# history is allocated as it fills and kept, per writer, and an agent has up to 3 writers per peer, so it is kept
# short: a request or reply writer sends at most one message per step to its peer, so 8 samples cover its last 8
# steps, and a late reader matches within a step or two (the first step waits up to `connect_timeout_s` for an
# unproven neighbour). At depth 32 each writer an agent first used cost it ~55 KiB,
# a third of it the history (`scripts/channel_memory.py`), and a restarted monitor is sent every writer's history
# again before it can count (it counts once every agent acks that its writers matched it: 8 samples need not cover
# a slow match). The action writer and the distributed shield's writers (several messages per step to one peer)
# keep 32.
PEER_WRITER_DEPTH = 8
WRITER_DEPTH = 32


def reliable_writer_qos(depth: int) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


WRITER_QOS = reliable_writer_qos(WRITER_DEPTH)
PEER_WRITER_QOS = reliable_writer_qos(PEER_WRITER_DEPTH)
BEST_EFFORT_INBOX_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=READER_DEPTH,
                                   reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)
BEST_EFFORT_WRITER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=16,
                                    reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)
EVENT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)


def inbox_qos(best_effort: bool) -> QoSProfile:
    return BEST_EFFORT_INBOX_QOS if best_effort else INBOX_QOS


def writer_qos(best_effort: bool, reliable: QoSProfile = PEER_WRITER_QOS) -> QoSProfile:
    """A protocol writer's QoS: the reliable profile given, or the best-effort one."""
    return BEST_EFFORT_WRITER_QOS if best_effort else reliable

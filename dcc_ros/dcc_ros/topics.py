"""Topic names of the swarm: every node names its topics through this module."""

from __future__ import annotations

MAP_TOPIC = "/dcc/map"
STATUS_TOPIC = "/dcc/status"
POSES_TOPIC = "/dcc/poses"
GOALS_TOPIC = "/dcc/goals"
COMM_STATS_TOPIC = "/dcc/comm_stats"
MONITOR_READY_TOPIC = "/dcc/monitor_ready"  # std_msgs/Bool, latched: the monitor counts from here on
MONITOR_HELLO_TOPIC = "/dcc/monitor_hello"  # std_msgs/String, latched: a name of this monitor's run (pid, start)
MONITOR_NODE = "dcc_monitor"  # the monitor's node: agents look for its readers in the graph
COMMANDED_TOPIC = "/dcc/commanded"  # PoseArray: the cells the last step commanded (the robots' targets)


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


def shield_topic(agent_id: int) -> str:
    """The inbox of the distributed shield's rounds: only `agent_id` subscribes to it."""
    return f"{agent_ns(agent_id)}/dcc/shield"


def ready_topic(agent_id: int) -> str:
    """std_msgs/Bool, latched: true once every endpoint of the agent is matched (the start barrier)."""
    return f"{agent_ns(agent_id)}/dcc/ready"


def monitor_ack_topic(agent_id: int) -> str:
    """std_msgs/String, latched: the hello of the monitor whose readers every writer of the agent has matched."""
    return f"{agent_ns(agent_id)}/dcc/monitor_ack"


def markers_topic(agent_id: int) -> str:
    return f"{agent_ns(agent_id)}/dcc/markers"


def goal_pose_topic(agent_id: int) -> str:
    return f"{agent_ns(agent_id)}/goal_pose"


def robot_pose_topic(agent_id: int, name: str = "pose") -> str:
    """A robot's pose report: `pose` (PoseStamped) by default, or e.g. `amcl_pose` (localization's output)."""
    return f"{agent_ns(agent_id)}/{name}"

"""The run's results: the simulator's episode records, the monitor's counts, and `summary.json`'s content."""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path


def read_episode_records(out: Path) -> list[dict]:
    """The simulator's episode records (`sim_results.jsonl`, one line per episode); none if it wrote none."""
    results = out / "sim_results.jsonl"
    if not results.exists():
        return []
    lines = [json.loads(ln) for ln in results.read_text().splitlines() if ln.strip()]
    return [record for record in lines if "episode_id" in record]


def read_start_failure(out: Path) -> dict | None:
    """The simulator's report of a run that never started (who was not matched), if it wrote one."""
    results = out / "sim_results.jsonl"
    if not results.exists():
        return None
    for ln in results.read_text().splitlines():
        if ln.strip() and "start_failure" in (record := json.loads(ln)):
            return record["start_failure"]
    return None


def start_failure_text(report: dict) -> str:
    """One line: which agents never matched, and what each of them lacked."""
    kinds = {"observation_reader": "no observation reader", "action_writer": "no action writer",
             "not_ready": "own endpoints not matched", "robot_pose": "no robot pose"}
    detail = "; ".join(f"{text}: {report[kind]}" for kind, text in kinds.items() if report.get(kind))
    return (f"the episode never started: after {report['waited_s']:.0f} s, agents {report['agents']} "
            f"never matched ({detail})")


def _shield_traffic(ep: dict) -> dict:
    """The distributed shield's messages per step (the agents' own counts, summed by the simulator)."""
    rounds = ep.get("shield_rounds") or []
    if not rounds:
        return {}
    steps = len(rounds)
    return {"shield_messages_per_step": ep["shield_messages"] / steps,
            "shield_bytes_per_step": ep["shield_bytes"] / steps,
            "shield_rounds_mean": statistics.fmean(rounds),
            "shield_rounds_p99": statistics.quantiles(rounds, n=100)[-1] if steps > 1 else float(rounds[0])}


def _lifelong(ep: dict, counted: dict) -> dict:
    """Lifelong MAPF: goals reached (the simulator's count), goals per step, and requests per goal reached."""
    if not ep.get("lifelong"):
        return {}
    goals = ep["goals_reached"]
    return {"lifelong": True, "throughput": ep["throughput"], "goals_reached": goals,
            "goals_reached_per_agent": ep["goals_reached_per_agent"],
            "requests_per_goal": counted.get("requests", ep["requests"]) / max(goals, 1),
            "goals_log": ep["reached_log"]}


def summarize(out: Path, started: float) -> dict:
    episodes = read_episode_records(out)
    monitor_file = out / "monitor_summary.json"
    monitor = json.loads(monitor_file.read_text()) if monitor_file.exists() else {}
    per_episode = monitor.get("episodes", {})
    rows = []
    for ep in episodes:
        counted = per_episode.get(str(ep["episode_id"]), {})
        times = ep["step_time_ms"] or [0.0]
        rows.append({
            "episode_id": ep["episode_id"], "case": ep["case"], "finished": ep["finished"],
            "success": ep["success"], "steps": ep["steps"],
            "requests": counted.get("requests", 0), "trace_requests": ep["requests"],
            "replies": counted.get("replies", 0), "declines": counted.get("declines", 0),
            "messages": counted.get("messages", 0), "bytes": counted.get("bytes", 0),
            "timeouts": ep["missing_actions"] + ep["agent_timeouts"],
            "missing_actions": ep["missing_actions"], "agent_wait_timeouts": ep["agent_timeouts"],
            "lost_agents": ep["lost_agents"], "rejoined_agents": ep["rejoined_agents"], "dropped": ep["dropped"],
            "step_time_ms": {"median": statistics.median(times),
                             "p95": statistics.quantiles(times, n=20)[-1] if len(times) > 1 else times[0]},
            "start_wait_s": ep["start_wait_s"], "start_phases": ep.get("start_phases", {}),
            "conflicts": ep.get("conflicts", 0), **_shield_traffic(ep), **_lifelong(ep, counted),
            **({"monitor_shield_messages": counted.get("shield_messages", 0),
                "monitor_shield_bytes": counted.get("shield_bytes", 0)} if ep.get("shield_rounds") else {}),
        })
    summary = dict(rows[-1]) if rows else {"success": False, "steps": 0, "requests": 0, "messages": 0,
                                           "bytes": 0, "timeouts": 0, "lost_agents": [],
                                           "step_time_ms": {"median": 0.0, "p95": 0.0}}
    summary["episodes"] = rows
    summary["wall_time_s"] = round(time.monotonic() - started, 3)
    return summary


def wait_for_monitor(out: Path, timeout_s: float) -> None:
    """Until the monitor has closed (fully counted) every episode the simulator ran: on a loaded machine it can
    lag the swarm by many steps, and stopping it early would lose the messages still queued for it."""
    summary = out / "monitor_summary.json"
    deadline = time.monotonic() + timeout_s
    ran = {record["episode_id"] for record in read_episode_records(out)}
    if not ran:
        return
    while time.monotonic() < deadline:
        try:
            if ran <= set(json.loads(summary.read_text()).get("closed_episodes", [])):
                return
        except (OSError, ValueError):
            pass
        time.sleep(0.1)

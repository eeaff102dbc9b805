"""Lifelong MAPF in the swarm (real rclpy processes over DDS): new goals travel in the Observation, and the trace
equals `dcc-eval --lifelong --form per-agent --trace` line for line; summary.json holds the throughput."""

from __future__ import annotations

import json
import random
from pathlib import Path

import pytest

from dcc_core.data.trace import read_trace

from .conftest import make_test_set, run_eval_trace, run_swarm

ROOT = Path(__file__).resolve().parents[1]
POLICY = ROOT / "models" / "dcc_policy.pt"  # trained: agents reach goals, so new ones are handed out
STEPS = 30
pytestmark = pytest.mark.ros


@pytest.mark.parametrize("shield", ["cs-pibt"])
def test_lifelong_swarm_trace_equals_dcc_eval(shield: str, ros_env: dict[str, str], tmp_path: Path) -> None:
    ros_env = dict(ros_env, ROS_DOMAIN_ID=str(random.SystemRandom().randrange(50, 60)))
    test_set = make_test_set(tmp_path, 10, 4, seed=21)
    flags = ["--shield", shield, "--max-steps", str(STEPS)]
    done = run_swarm(POLICY, test_set, tmp_path / "swarm", ros_env, "--lifelong", "--agents-per-process", "2", *flags)
    assert done.returncode == 0, done.stdout + done.stderr
    run_eval_trace(POLICY, test_set, tmp_path / "eval.jsonl", None, STEPS, "--shield", shield, "--lifelong",
                   "--json", str(tmp_path / "eval.json"))
    swarm = read_trace(tmp_path / "swarm" / "trace.jsonl")
    expected = read_trace(tmp_path / "eval.jsonl")
    assert len(swarm) == len(expected) == STEPS  # a lifelong episode runs all its steps
    for got, want in zip(swarm, expected, strict=True):
        assert got == want, f"step {want['step']} differs"
    record = json.loads((tmp_path / "eval.json").read_text())
    summary = json.loads((tmp_path / "swarm" / "summary.json").read_text())
    assert record["goals_reached"] > 4, "every agent should reach more than its first goal"
    assert summary["goals_reached"] == record["goals_reached"]
    assert summary["goals_reached_per_agent"] == record["per_case_lifelong"][0]["goals_reached_per_agent"]
    assert summary["throughput"] == pytest.approx(record["throughput"])
    assert summary["requests_per_goal"] == pytest.approx(summary["trace_requests"] / summary["goals_reached"])
    steps = [entry[0] for entry in summary["goals_log"]]
    assert steps == sorted(steps) and len(steps) == summary["goals_reached"]

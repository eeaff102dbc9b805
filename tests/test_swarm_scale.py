"""The swarm at scale and across hosts: start-up failures, discovery modes, bag formats, network namespaces.

Real rclpy nodes in separate OS processes over Fast DDS, each test in its own DDS domain.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from .conftest import make_test_set, run_swarm

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def four_agents(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_test_set(tmp_path_factory.mktemp("instances"), 12, 4, 3)


def test_a_run_that_never_started_exits_non_zero_and_names_the_agents(lively_policy: Path, four_agents: Path,
                                                                      ros_env: dict[str, str], tmp_path: Path) -> None:
    # Agent processes need over a second to import torch and load the policy: 0.3 s is never enough.
    done = run_swarm(lively_policy, four_agents, tmp_path / "o", ros_env, "--start-timeout", "0.3")
    assert done.returncode == 1, done.stdout + done.stderr
    assert "failure in 0 steps" not in done.stdout
    line = done.stderr.strip().splitlines()[-1]
    assert "the episode never started" in line and "never matched" in line, line
    report = json.loads((tmp_path / "o" / "summary.json").read_text())["start_failure"]
    assert report["agents"] and set(report["agents"]) <= set(range(4))
    assert f"agents {report['agents']}" in line
    assert set(report["agents"]) == set(report["observation_reader"]) | set(report["action_writer"]) | set(
        report["not_ready"])

"""One source of defaults: the nodes' config dataclasses, dcc-swarm's flags and the launch file all agree with
`dcc_ros/config/swarm.yaml`, and real nodes started with that file hold exactly its parameters."""

from __future__ import annotations

import json
import signal
import subprocess
from dataclasses import asdict, fields
from pathlib import Path

import pytest
import yaml

from dcc_core.planning.shield import DEFAULT_RESCUE_AFTER, DEFAULT_RESCUE_STEPS, DEFAULT_STALL_STEPS
from dcc_ros.agent_node import AgentConfig
from dcc_ros.fake_robots import FakeRobotsConfig
from dcc_ros.monitor_node import MonitorConfig
from dcc_ros.params import (
    AGENTS,
    DEFAULTS_FILE,
    FAKE_ROBOTS,
    LAUNCH_ARGUMENTS,
    MONITOR,
    SIM,
    launch_parameters,
    load_defaults,
)
from dcc_ros.runtime import EXECUTORS
from dcc_ros.sim_node import SimConfig
from dcc_ros.swarm.cli import build_parser
from dcc_ros.swarm.plan import write_params

from .conftest import BIN

PROCS = Path(__file__).parent / "ros_procs"
DEFAULTS = load_defaults()
# The shield's tuning stays dcc_core.planning.shield's (dcc-eval shares it): the simulator's only fields not in
# the file.
SHIELD_TUNING = {"shield_stall_steps": DEFAULT_STALL_STEPS, "shield_rescue_after": DEFAULT_RESCUE_AFTER,
                 "shield_rescue_steps": DEFAULT_RESCUE_STEPS}
# Parameters of an agent process beside its AgentConfig (agent_ids is each process's own, not a default).
AGENT_HOST = {"policy", "precreate_publishers", "shared_weights_dir", "executor"}
# What rclpy declares on every node.
ROS_OWN = {"use_sim_time", "start_type_description_service"}


def expected_node_parameters(section: str) -> dict:
    """The parameters a node started with the defaults file holds: the file's section, plus the simulator's
    shield tuning."""
    return {**DEFAULTS[section], **(SHIELD_TUNING if section == SIM else {})}


@pytest.mark.parametrize(("section", "config", "outside"), [
    (SIM, SimConfig, {"executor"}), (MONITOR, MonitorConfig, {"executor"}),
    (AGENTS, AgentConfig, AGENT_HOST), (FAKE_ROBOTS, FakeRobotsConfig, {"executor"})])
def test_node_config_defaults_equal_the_defaults_file(section: str, config: type, outside: set[str]) -> None:
    own = {k: v for k, v in DEFAULTS[section].items() if k not in outside}
    defaults = {k: v for k, v in asdict(config()).items() if not (section == SIM and k in SHIELD_TUNING)}
    assert defaults == own
    # A parameter's type is fixed by its default: 180 in the file for a float field would be refused.
    assert {k: type(v) for k, v in defaults.items()} == {k: type(v) for k, v in own.items()}
    assert set(DEFAULTS[section]) - {f.name for f in fields(config)} == outside
    assert DEFAULTS[section]["executor"] == EXECUTORS[0]


def test_defaults_file_holds_one_section_per_node_and_loads_as_ros_parameters() -> None:
    assert set(DEFAULTS) == {SIM, MONITOR, AGENTS, FAKE_ROBOTS}
    raw = yaml.safe_load(DEFAULTS_FILE.read_text())
    assert all(set(section) == {"ros__parameters"} for section in raw.values())
    assert {s["num_agents"] for s in (DEFAULTS[SIM], DEFAULTS[MONITOR], DEFAULTS[FAKE_ROBOTS])} == {8}


def test_swarm_flags_default_to_the_defaults_file(tmp_path: Path) -> None:
    args = build_parser().parse_args(["--policy", "p.pt", "--out", str(tmp_path)])
    sim, monitor, agents = DEFAULTS[SIM], DEFAULTS[MONITOR], DEFAULTS[AGENTS]
    flag_defaults = {
        "case": sim["case"], "map_size": sim["map_size"], "agents": [sim["num_agents"]], "seed": sim["seed"],
        "density": sim["density"], "episodes": sim["episodes"], "max_steps": sim["max_steps"],
        "step_deadline": sim["step_deadline_s"], "start_timeout": sim["start_timeout_s"],
        "lost_after": sim["lost_after_steps"], "pose_source": sim["pose_source"], "shield": sim["shield"],
        "shield_top_priority": sim["shield_top_priority"], "executor": sim["executor"],
        "bag_storage": monitor["bag_storage"], "best_effort": monitor["best_effort"],
        "wait_timeout": agents["request_timeout_s"], "inject_drop_rate": agents["inject_drop_rate"],
        "inject_delay": agents["inject_delay_s"], "markers": agents["publish_markers"],
        **SHIELD_TUNING,
    }
    assert {flag: getattr(args, flag) for flag in flag_defaults} == flag_defaults
    assert agents["request_timeout_s"] == agents["reply_timeout_s"]  # one --wait-timeout sets both
    assert (args.comm_mode or "") == agents["comm_mode"]

    # The files a default run writes: the defaults file's values, but for what belongs to the run.
    args.agents = 8
    files = write_params(tmp_path, args, 8)
    written = {name: next(iter(yaml.safe_load(files[name].read_text()).values()))["ros__parameters"]
               for name in ("dcc_sim", "dcc_monitor", "agents", "dcc_fake_robots")}
    # The start waits for the monitor dcc-swarm runs, which expects one writer per other agent on each inbox.
    run_own = {"dcc_sim": {"trace_path", "result_path", "instance_path", "wait_for_monitor"},
               "dcc_monitor": {"out_dir", "inbox_writers"},
               "agents": {"policy", "num_agents", "inbox_readers", "shared_weights_dir"}, "dcc_fake_robots": set()}
    for name, section in (("dcc_sim", SIM), ("dcc_monitor", MONITOR), ("agents", AGENTS),
                          ("dcc_fake_robots", FAKE_ROBOTS)):
        expected = expected_node_parameters(section)
        assert set(written[name]) == set(expected), name
        assert {k: v for k, v in written[name].items() if k not in run_own[name]} == \
            {k: v for k, v in expected.items() if k not in run_own[name]}, name
    assert written["dcc_sim"]["wait_for_monitor"] and written["dcc_monitor"]["inbox_writers"] == 7


def test_launch_arguments_override_the_defaults_file() -> None:
    untouched = launch_parameters(DEFAULTS, {name: str(DEFAULTS[sections[0]][name])
                                             for name, sections in LAUNCH_ARGUMENTS.items()})
    # The launch gives every node the simulator's agent count (an agent's own default, 0, means unknown), and
    # starts the first episode once its monitor has matched every agent's writer to each inbox.
    n = DEFAULTS[SIM]["num_agents"]
    assert untouched == {SIM: {**DEFAULTS[SIM], "wait_for_monitor": True},
                         MONITOR: {**DEFAULTS[MONITOR], "inbox_writers": n - 1},
                         AGENTS: {**DEFAULTS[AGENTS], "num_agents": n}}
    given = launch_parameters(DEFAULTS, {"num_agents": "4", "seed": "3", "executor": "single"})
    for section in (SIM, MONITOR, AGENTS):
        assert given[section]["num_agents"] == 4 and given[section]["executor"] == "single"
    assert given[SIM]["seed"] == 3 and given[SIM]["map_size"] == DEFAULTS[SIM]["map_size"]
    assert given[AGENTS]["request_timeout_s"] == DEFAULTS[AGENTS]["request_timeout_s"]


@pytest.mark.ros
def test_nodes_started_with_the_defaults_file_hold_its_parameters(ros_env: dict[str, str], tmp_path: Path) -> None:
    nodes = {"dcc_sim": SIM, "dcc_monitor": MONITOR, "dcc_fake_robots": FAKE_ROBOTS}
    procs = {name: subprocess.Popen([str(BIN / name), "--ros-args", "--params-file", str(DEFAULTS_FILE)],
                                    env=ros_env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for name in nodes}
    try:
        reader = subprocess.run([str(BIN / "python"), str(PROCS / "param_reader.py"), *nodes], env=ros_env,
                                capture_output=True, text=True, timeout=240)
    finally:
        for proc in procs.values():
            proc.send_signal(signal.SIGINT)
        errors = {name: proc.communicate(timeout=60)[1] for name, proc in procs.items()}
    assert reader.returncode == 0, (reader.stderr, errors)
    held = json.loads(reader.stdout)
    for name, section in nodes.items():
        params = {k: v for k, v in held[name].items() if k not in ROS_OWN}
        assert params == expected_node_parameters(section), name

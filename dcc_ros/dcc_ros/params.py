"""Node configuration: one typed dataclass per node, declared as its ROS parameters, and the defaults file.

`config/swarm.yaml` holds the defaults of every node, one section per node in the ros2 params-file form. The
nodes' dataclasses carry the same defaults (so a node started bare behaves as one started with the file;
tests/test_params.py checks they agree), and `dcc-swarm` and `launch/swarm.launch.py` start from the file,
their flags and launch arguments overriding it.
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import Any, TypeVar

import yaml
from rclpy.node import Node

T = TypeVar("T")

DEFAULTS_FILE = Path(__file__).resolve().parents[1] / "config" / "swarm.yaml"
# The sections of the defaults file: the node names of a bare `dcc_sim`, `dcc_monitor`, `dcc_agent`, ...
SIM, MONITOR, AGENTS, FAKE_ROBOTS = "dcc_sim", "dcc_monitor", "dcc_agent_host", "dcc_fake_robots"


def declare_config(node: Node, cls: type[T]) -> T:
    """Declare every field of the dataclass `cls` as a parameter of `node` with the field's default (which
    fixes the parameter's type) and return the values the node was started with."""
    defaults = cls()
    for f in fields(cls):
        node.declare_parameter(f.name, getattr(defaults, f.name))
    return cls(**{f.name: node.get_parameter(f.name).value for f in fields(cls)})


def load_defaults(path: str | Path = DEFAULTS_FILE) -> dict[str, dict[str, Any]]:
    """Section (node name) -> its parameters, as the defaults file sets them."""
    data = yaml.safe_load(Path(path).read_text())
    return {node: dict(section["ros__parameters"]) for node, section in data.items()}


# The arguments of launch/swarm.launch.py: name -> the sections whose parameter of that name it sets (its
# default is the first section's value).
LAUNCH_ARGUMENTS: dict[str, tuple[str, ...]] = {
    "policy": (AGENTS,), "num_agents": (SIM, MONITOR, AGENTS), "map_size": (SIM,), "seed": (SIM,),
    "test_set": (SIM,), "case": (SIM,), "comm_mode": (AGENTS,), "trace_path": (SIM,), "out_dir": (MONITOR,),
    "executor": (SIM, MONITOR, AGENTS),
}


def _typed(default: Any, text: str) -> Any:  # noqa: ANN401 - a parameter value of the default's type
    """A launch argument (always text) as a value of the parameter's type: a mistyped value would be refused."""
    if isinstance(default, bool):
        return text.strip().lower() in ("true", "1", "yes")
    if isinstance(default, int):
        return int(text)
    if isinstance(default, float):
        return float(text)
    return text


def launch_parameters(defaults: dict[str, dict[str, Any]], given: dict[str, str]) -> dict[str, dict[str, Any]]:
    """Each launched node's parameters: the defaults file's section with the launch arguments `given` over it."""
    params = {section: dict(defaults[section]) for section in (SIM, MONITOR, AGENTS)}
    for name, text in given.items():
        for section in LAUNCH_ARGUMENTS[name]:
            params[section][name] = _typed(defaults[section][name], text)
    # The launch starts a monitor with the swarm: the first episode waits until it counts every inbox.
    n, agents = params[SIM]["num_agents"], params[AGENTS]
    params[SIM]["wait_for_monitor"] = True
    params[MONITOR]["inbox_writers"] = n - 1 if agents.get("precreate_publishers") and agents.get("num_agents") else 0
    return params

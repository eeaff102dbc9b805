"""Signed by default on every entry point: the launch file's key handling, key files, and its nodes' messages."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
import yaml

from dcc_ros.keys import SWARM_KEY_ENV, SWARM_KEY_FILE_ENV, key_from_env, launch_key_env, read_key_file, write_key_file
from dcc_ros.params import AGENTS, MONITOR, SIM, launch_parameters, load_defaults

from .conftest import BIN

PROCS = Path(__file__).parent / "ros_procs"


def test_every_launch_signs_unless_told_not_to(tmp_path: Path) -> None:
    fresh = launch_key_env({})
    assert set(fresh) == {SWARM_KEY_ENV} and len(bytes.fromhex(fresh[SWARM_KEY_ENV])) == 16
    assert launch_key_env({}) != fresh, "a fresh key per launch"
    given = {SWARM_KEY_ENV: "ab" * 16}
    assert launch_key_env(given) == {}, "a key in the environment is kept"
    assert launch_key_env(given, no_auth=True) == {SWARM_KEY_ENV: None, SWARM_KEY_FILE_ENV: None}
    with pytest.raises(ValueError, match="at least 16 bytes"):
        launch_key_env({SWARM_KEY_ENV: "abcd"})
    path = tmp_path / "swarm.key"
    key = write_key_file(path)
    assert path.stat().st_mode & 0o777 == 0o600
    assert launch_key_env({}, key_file=str(path)) == {SWARM_KEY_FILE_ENV: str(path.resolve())}
    assert launch_key_env({SWARM_KEY_FILE_ENV: str(path)}) == {SWARM_KEY_FILE_ENV: str(path.resolve())}
    assert key_from_env({SWARM_KEY_FILE_ENV: str(path)}) == key == read_key_file(path)


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660])
def test_a_key_file_others_can_read_is_refused(tmp_path: Path, mode: int) -> None:
    path = tmp_path / "swarm.key"
    write_key_file(path)
    path.chmod(mode)
    with pytest.raises(ValueError, match="chmod 600"):
        read_key_file(path)
    with pytest.raises(ValueError, match="chmod 600"):
        launch_key_env({}, key_file=str(path))


def test_a_bad_key_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="No such file"):
        read_key_file(tmp_path / "missing.key")
    path = tmp_path / "short.key"
    write_key_file(path, b"\x01" * 4)
    with pytest.raises(ValueError, match="at least 16 bytes"):
        read_key_file(path)
    (tmp_path / "dir.key").mkdir()
    with pytest.raises(ValueError, match="not a regular file"):
        read_key_file(tmp_path / "dir.key")


@pytest.mark.ros
def test_the_launch_paths_messages_are_signed(lively_policy: Path, ros_env: dict[str, str], tmp_path: Path) -> None:
    """The nodes the launch file starts, with the parameters and the environment it gives them (no `launch`
    package here): every observation and action on the wire carries a valid tag under the launch's key."""
    env = {k: v for k, v in ros_env.items() if k not in (SWARM_KEY_ENV, SWARM_KEY_FILE_ENV)}
    changes = launch_key_env(env)
    assert set(changes) == {SWARM_KEY_ENV}
    env.update(changes)
    n, steps = 3, 16
    params = launch_parameters(load_defaults(), {"num_agents": str(n), "map_size": "10", "seed": "2",
                                                 "policy": str(lively_policy),
                                                 "trace_path": str(tmp_path / "trace.jsonl")})
    params[SIM]["max_steps"] = steps  # the launch runs the paper's limit; a short episode is enough here
    files = {}
    for name, section in (("dcc_sim", SIM), ("dcc_monitor", MONITOR), ("/**", AGENTS)):
        files[section] = tmp_path / f"{section}.yaml"
        files[section].write_text(yaml.safe_dump({name: {"ros__parameters": params[section]}}))
    py = str(BIN / "python")
    probe = subprocess.Popen([py, str(PROCS / "signed_probe.py"), str(n), "40", "120"], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    agents = [subprocess.Popen([py, "-m", "dcc_ros.agent_node", "--ros-args", "-r", f"__node:=dcc_agent_host_{i}",
                                "--params-file", str(files[AGENTS]), "-p", f"agent_ids:={i}"], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for i in range(n)]
    # The launch's monitor: the simulator starts the episode once it has matched every inbox writer.
    agents.append(subprocess.Popen([py, "-m", "dcc_ros.monitor_node", "--ros-args", "--params-file",
                                    str(files[MONITOR])], env=env, stdout=subprocess.DEVNULL,
                                   stderr=subprocess.DEVNULL))
    try:
        sim = subprocess.run([py, "-m", "dcc_ros.sim_node", "--ros-args", "--params-file", str(files[SIM])],
                             env=env, capture_output=True, text=True, timeout=240)
        assert sim.returncode == 0, sim.stderr[-2000:]
        out, err = probe.communicate(timeout=150)
    finally:
        for proc in agents:
            proc.terminate()
        for proc in agents:
            proc.wait(timeout=30)
    counts = json.loads(out.strip().splitlines()[-1])
    assert counts["heard"] >= 40, (counts, err[-2000:])
    assert counts["unsigned"] == 0 and counts["valid"] == counts["heard"], counts
    assert counts["valid_under_other_key"] == 0
    trace = [json.loads(ln) for ln in (tmp_path / "trace.jsonl").read_text().splitlines()]
    assert len(trace) == steps, "the simulator took the agents' signed actions every step"


def test_without_the_key_a_signed_message_is_not_genuine() -> None:
    from dcc_ros import wire

    tag = b"\x01" * 16
    assert not wire.mac_ok(None, b"payload", tag), "a node without the key cannot accept a signed message"
    assert wire.mac_ok(None, b"payload", b""), "unsigned traffic in an unsigned (--no-auth) swarm"


@pytest.mark.ros
def test_an_agent_without_the_key_drops_signed_traffic_and_says_why_once(lively_policy: Path,
                                                                         ros_env: dict[str, str],
                                                                         tmp_path: Path) -> None:
    signed = dict(ros_env, **{SWARM_KEY_ENV: "cd" * 16})
    keyless = {k: v for k, v in ros_env.items() if k not in (SWARM_KEY_ENV, SWARM_KEY_FILE_ENV)}
    py = str(BIN / "python")
    agent = subprocess.Popen([py, "-m", "dcc_ros.agent_node", "--ros-args", "-p", "agent_ids:=0-1",
                              "-p", "num_agents:=2", "-p", f"policy:={lively_policy}"], env=keyless,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        sim = subprocess.run([py, "-m", "dcc_ros.sim_node", "--ros-args", "-p", "num_agents:=2", "-p", "map_size:=8",
                              "-p", "max_steps:=4", "-p", "step_deadline_s:=0.5", "-p", "lost_after_steps:=100",
                              "-p", f"trace_path:={tmp_path / 'trace.jsonl'}"], env=signed, capture_output=True,
                             text=True, timeout=180)
        assert sim.returncode == 0, sim.stderr[-2000:]
    finally:
        agent.send_signal(2)
        log, _ = agent.communicate(timeout=30)
    trace = [json.loads(ln) for ln in (tmp_path / "trace.jsonl").read_text().splitlines()]
    assert len(trace) == 4 and all(a == 4 for rec in trace for a in rec["actions"]), "no agent acted on them"
    why = [ln for ln in log.splitlines() if "observation-signed-but-this-node-has-no-swarm-key" in ln]
    # Each of the two agents drops every observation and says so once; the exit line counts them.
    assert sum("dropping" in ln for ln in why) == 2, log[-3000:]
    assert all("'observation-signed-but-this-node-has-no-swarm-key': 4" in ln for ln in why if "dropped {" in ln)

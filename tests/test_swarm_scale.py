"""The swarm at scale and across hosts: start-up failures, discovery modes, bag formats, network namespaces.

Real rclpy nodes in separate OS processes over Fast DDS, each test in its own DDS domain.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from dcc_core.trace import read_trace

from .conftest import make_test_set, run_eval_trace, run_swarm, swarm_command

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


def bag_messages(bag: Path) -> list[tuple]:
    """Every protocol message in a rosbag2 (either storage), as comparable tuples: what was said, not when."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    for name in ("Request", "Reply", "EpisodeStatus"):
        store.register(get_types_from_msg((ROOT / "msg_schemas" / "msg" / f"{name}.msg").read_text(),
                                          f"dcc_msgs/msg/{name}"))
    rows = []
    with AnyReader([bag], default_typestore=store) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.msgtype == "dcc_msgs/msg/EpisodeStatus":
                rows.append((conn.topic, msg.step, msg.state, msg.agents_on_goal, msg.requests))
            else:
                rows.append((conn.topic, msg.step, msg.sender_id, msg.receiver_id, msg.dx, msg.dy,
                             getattr(msg, "requested", True), bytes(msg.message.tobytes())))
    return sorted(rows)


def test_bag_is_mcap_by_default_and_sqlite3_on_request_with_the_same_messages(
        lively_policy: Path, four_agents: Path, ros_env: dict[str, str], tmp_path: Path) -> None:
    runs = {}
    for storage in ("mcap", "sqlite3"):
        extra = ("--bag",) if storage == "mcap" else ("--bag", "--bag-storage", "sqlite3")
        done = run_swarm(lively_policy, four_agents, tmp_path / storage, ros_env, *extra, "--max-steps", "8")
        assert done.returncode == 0, done.stdout + done.stderr
        bag = tmp_path / storage / "bag"
        metadata = (bag / "metadata.yaml").read_text()
        assert f"storage_identifier: {storage}" in metadata
        assert list(bag.glob("*.mcap" if storage == "mcap" else "*.db3"))
        runs[storage] = bag_messages(bag)
    summary = json.loads((tmp_path / "mcap" / "summary.json").read_text())
    requests = [r for r in runs["mcap"] if r[0].endswith("/request") and r[6]]
    assert len(requests) == summary["requests"] > 0
    assert runs["mcap"] == runs["sqlite3"]


# --- one swarm across hosts: network namespaces joined by a bridge --------------------------------------------
SUBNET = "10.200.0"  # addresses only inside the namespaces this test makes


def ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


@pytest.fixture
def hosts() -> Iterator[dict[str, str]]:
    """Three "hosts" (network namespaces, eth0 = 10.200.0.1-3/24, multicast off: discovery must go through the
    server) on one bridge in a fourth namespace. Nothing of the machine's own network is touched."""
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2): cannot make network namespaces")
    tag = f"dcc{os.getpid() % 100000}"
    bridge, names = f"{tag}br", {"sim": f"{tag}s", "a": f"{tag}a", "b": f"{tag}b"}
    made: list[str] = []
    try:
        for ns in (bridge, *names.values()):
            done = ip("netns", "add", ns)
            if done.returncode != 0:
                pytest.skip(f"cannot make network namespaces here (`ip netns add`: {done.stderr.strip()})")
            made.append(ns)
        steps = [("-n", bridge, "link", "add", "br0", "type", "bridge"), ("-n", bridge, "link", "set", "br0", "up")]
        for k, ns in enumerate(names.values(), start=1):
            steps += [("-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", f"p{k}", "netns", bridge),
                      ("-n", ns, "addr", "add", f"{SUBNET}.{k}/24", "dev", "eth0"),
                      ("-n", ns, "link", "set", "eth0", "multicast", "off"),
                      ("-n", ns, "link", "set", "eth0", "up"), ("-n", ns, "link", "set", "lo", "up"),
                      ("-n", bridge, "link", "set", f"p{k}", "master", "br0"),
                      ("-n", bridge, "link", "set", f"p{k}", "up")]
        for step in steps:
            done = ip(*step)
            if done.returncode != 0:
                pytest.skip(f"cannot build the namespaces' network (`ip {' '.join(step)}`: {done.stderr.strip()})")
        yield names
    finally:
        for ns in made:
            ip("netns", "del", ns)


def test_one_swarm_across_three_hosts_equals_the_in_process_rollout(lively_policy: Path, four_agents: Path,
                                                                    ros_env: dict[str, str], hosts: dict[str, str],
                                                                    tmp_path: Path) -> None:
    from dcc_ros.swarm import discovery_server_binary

    server = f"{SUBNET}.1:11811"
    env = dict(ros_env, ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET", DCC_SWARM_KEY="5a" * 16,
               FASTRTPS_DEFAULT_PROFILES_FILE=str(ROOT / "dcc_ros" / "config" / "fastdds_udp_only.xml"))
    netns = ["ip", "netns", "exec"]
    procs = {"server": subprocess.Popen([*netns, hosts["sim"], discovery_server_binary(), "-i", "0", "-l",
                                         f"{SUBNET}.1", "-p", "11811"], env=env, stdout=subprocess.DEVNULL,
                                        stderr=subprocess.STDOUT)}
    parts = {"sim": ("--agents-here", "none"), "a": ("--agents-here", "0,2", "--no-sim"),
             "b": ("--agents-here", "1,3", "--no-sim")}
    try:
        for host, extra in parts.items():
            procs[host] = subprocess.Popen([*netns, hosts[host], *swarm_command(
                lively_policy, four_agents, tmp_path / host, "--discovery-server", server, *extra)], env=env,
                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        outputs = {host: procs[host].communicate(timeout=300)[0] for host in parts}
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    for host in parts:
        assert procs[host].returncode == 0, f"{host}: {outputs[host]}"
    assert sorted(p.name for p in (tmp_path / "a" / "logs").glob("dcc_agent*.log")) == ["dcc_agent_0.log",
                                                                                       "dcc_agent_2.log"]
    run_eval_trace(lively_policy, four_agents, tmp_path / "eval.jsonl")
    swarm, expected = read_trace(tmp_path / "sim" / "trace.jsonl"), read_trace(tmp_path / "eval.jsonl")
    assert len(swarm) == len(expected) > 0
    for got, want in zip(swarm, expected, strict=True):
        assert got == want, f"step {want['step']} differs"
    summary = json.loads((tmp_path / "sim" / "summary.json").read_text())
    assert summary["discovery"] == "server" and summary["timeouts"] == 0
    assert summary["requests"] == sum(len(r["requests"]) for r in swarm)

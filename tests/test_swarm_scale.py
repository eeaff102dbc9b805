"""The swarm at scale and across hosts: start-up failures, discovery modes, bag formats, network namespaces.

Real rclpy nodes in separate OS processes over Fast DDS, each test in its own DDS domain.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from dcc_core.data.trace import read_trace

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
WHITELIST_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>dcc_udp</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList><address>{address}</address></interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="dcc_udp_participant" is_default_profile="true">
    <rtps>
      <userTransports><transport_id>dcc_udp</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
"""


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
    server = f"{SUBNET}.1:11811"
    env = dict(ros_env, ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET", DCC_SWARM_KEY="5a" * 16)
    netns = ["ip", "netns", "exec"]
    procs: dict[str, subprocess.Popen] = {}
    parts = {"sim": ("--agents-here", "none", "--serve-discovery"), "a": ("--agents-here", "0,2", "--no-sim"),
             "b": ("--agents-here", "1,3", "--no-sim")}
    try:
        for k, (host, extra) in enumerate(parts.items(), start=1):
            # Each host: UDP only, on its own swarm interface only (the README's multi-host profile).
            profile = tmp_path / f"fastdds_{host}.xml"
            profile.write_text(WHITELIST_PROFILE.format(address=f"{SUBNET}.{k}"))
            procs[host] = subprocess.Popen([*netns, hosts[host], *swarm_command(
                lively_policy, four_agents, tmp_path / host, "--discovery-server", server, *extra)],
                env=dict(env, FASTRTPS_DEFAULT_PROFILES_FILE=str(profile)),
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


# --- faults at scale: 64 agent processes (minutes and GBs: only with DCC_SCALE_TESTS=1) -------------------------
scale = pytest.mark.skipif(os.environ.get("DCC_SCALE_TESTS") != "1",
                           reason="64-process runs take minutes of a 2-core machine; set DCC_SCALE_TESTS=1")
DEADLINE_S = 10.0  # the simulator's step deadline at this scale (dcc-swarm's default)


@pytest.fixture(scope="module")
def sixty_four_agents(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_test_set(tmp_path_factory.mktemp("scale"), 40, 64, 21)


def start_killing(policy: Path, test_set: Path, out: Path, env: dict[str, str], *extra: str) -> subprocess.Popen:
    """A 64-process swarm whose agent 3 is SIGKILLed at step 6."""
    from .test_faults import agent_process, wait_for_steps

    proc = subprocess.Popen(swarm_command(policy, test_set, out, "--step-deadline", str(DEADLINE_S),
                                          "--start-timeout", "900", *extra),
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wait_for_steps(out / "trace.jsonl", 6, timeout=1200)
    agent_process(proc, 3).send_signal(signal.SIGKILL)
    return proc


def no_wait_past_the_bound(out: Path) -> None:
    record = json.loads((out / "sim_results.jsonl").read_text().splitlines()[0])
    later = record["step_time_ms"][1:]  # step 0 has a longer deadline (fresh endpoints)
    assert max(later) <= 1.25 * DEADLINE_S * 1e3, f"a step took {max(later):.0f} ms"


@scale
def test_sigkilled_agent_at_64_processes_is_lost_and_the_episode_completes(
        lively_policy: Path, sixty_four_agents: Path, ros_env: dict[str, str], tmp_path: Path) -> None:
    out = tmp_path / "o"
    proc = start_killing(lively_policy, sixty_four_agents, out, ros_env, "--max-steps", "16")
    output, _ = proc.communicate(timeout=900)
    assert proc.returncode == 0, output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 16 or summary["success"]
    assert [lost["agent"] for lost in summary["lost_agents"]] == [3] and not summary["rejoined_agents"]
    trace = read_trace(out / "trace.jsonl")
    assert len(trace) == summary["steps"]
    assert all(rec["actions"][3] == 4 for rec in trace[summary["lost_agents"][0]["step"]:])
    no_wait_past_the_bound(out)


@scale
def test_killed_agent_at_64_processes_is_respawned_and_rejoins(
        lively_policy: Path, sixty_four_agents: Path, ros_env: dict[str, str], tmp_path: Path) -> None:
    import time

    from .test_faults import wait_for_steps

    out = tmp_path / "o"
    proc = start_killing(lively_policy, sixty_four_agents, out, ros_env, "--max-steps", "100000", "--respawn")
    log = out / "logs" / "dcc_agent_3.log"
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and log.read_text().count("endpoints matched") < 2:
        time.sleep(0.5)  # the respawned process is up and matched
    killed_at = sum(1 for _ in (out / "trace.jsonl").open())
    wait_for_steps(out / "trace.jsonl", killed_at + 5, timeout=300)
    proc.send_signal(signal.SIGINT)
    output, _ = proc.communicate(timeout=300)
    assert proc.returncode == 130, output
    assert "respawning dcc_agent_3" in output
    summary = json.loads((out / "summary.json").read_text())
    # The loss and the rejoin: the launcher records the death and restart; forked from the zygote, the new
    # process is often back before the step deadline, so the simulator need not have declared it lost.
    assert [(r["process"], r["agents"], r["exit"]) for r in summary["respawns"]] == [("dcc_agent_3", [3], -9)]
    lost = [e for e in summary["lost_agents"] if e["agent"] == 3]
    back = [e for e in summary["rejoined_agents"] if e["agent"] == 3]
    assert len(lost) == len(back) and all(b["step"] > lo["step"] for lo, b in zip(lost, back, strict=True))
    trace = read_trace(out / "trace.jsonl")
    assert any(rec["actions"][3] != 4 for rec in trace[killed_at + 2:]), "the respawned agent acts again"
    no_wait_past_the_bound(out)


def test_discovery_server_runs_with_the_large_swarm_profile(lively_policy: Path, four_agents: Path,
                                                            ros_env: dict[str, str], tmp_path: Path) -> None:
    # Above 32 agents a host of a multi-host swarm takes the UDP-only profile; the discovery server takes its own of
    # the same file by flag (4 MiB socket buffers) and must still be a server that the swarm discovers through.
    from dcc_ros.transport import UDP_PROFILE

    env = dict(ros_env, FASTRTPS_DEFAULT_PROFILES_FILE=str(UDP_PROFILE))
    done = run_swarm(lively_policy, four_agents, tmp_path / "o", env, "--discovery", "server", "--max-steps", "6")
    assert done.returncode == 0, done.stdout + done.stderr
    server_log = (tmp_path / "o" / "logs" / "discovery_server.log").read_text()
    assert "Participant Type:   SERVER" in server_log, server_log
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["discovery"] == "server" and summary["steps"] == 6 and summary["timeouts"] == 0


@scale
def test_distributed_shield_at_64_processes_under_loss_and_a_sigkill_never_conflicts(
        lively_policy: Path, sixty_four_agents: Path, ros_env: dict[str, str], tmp_path: Path) -> None:
    """64 agent processes agree on their moves themselves with 10 % of their incoming messages dropped, and agent 3
    is SIGKILLed at step 6: the simulator's audit finds no conflict and the episode completes."""
    out = tmp_path / "o"
    proc = start_killing(lively_policy, sixty_four_agents, out, ros_env, "--max-steps", "16", "--shield",
                         "distributed", "--inject-drop-rate", "0.1", "--wait-timeout", "1.0", "--shield-timeout",
                         "1.0")
    output, _ = proc.communicate(timeout=900)
    assert proc.returncode == 0, output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["conflicts"] == 0
    assert summary["steps"] == 16 or summary["success"]
    assert 3 in [lost["agent"] for lost in summary["lost_agents"]]
    trace = read_trace(out / "trace.jsonl")
    assert len(trace) == summary["steps"]
    assert all(r != -0.5 for rec in trace for r in rec["rewards"]), "an agreed move never collides"

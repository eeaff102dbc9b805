"""The decentralized swarm: real rclpy nodes in separate OS processes over Fast DDS.

What must hold: for the same policy file and instance, `dcc-swarm`'s trace equals the in-process per-agent rollout
(`dcc-eval --form per-agent --trace`) line for line, and the monitor's request count equals the trace's.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import psutil
import pytest

from dcc_core.data.trace import read_trace

from .conftest import BIN, MAX_STEPS, make_test_set, run_eval_trace, run_swarm

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.ros

# (map size, agents, seed): 10 fixed instances up to 16 agents.
INSTANCES = [(10, 2, 0), (10, 3, 1), (10, 4, 2), (12, 4, 3), (12, 6, 4), (14, 6, 5), (14, 8, 6), (16, 8, 7),
             (16, 12, 8), (20, 16, 9)]


@pytest.fixture(scope="module")
def instance_files(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    folder = tmp_path_factory.mktemp("instances")
    return [make_test_set(folder, m, n, seed) for m, n, seed in INSTANCES]


@pytest.mark.parametrize("index", range(len(INSTANCES)))
def test_swarm_trace_equals_in_process_per_agent_rollout(index: int, lively_policy: Path,
                                                          instance_files: list[Path], ros_env: dict[str, str],
                                                          tmp_path: Path) -> None:
    test_set = instance_files[index]
    per_process = "4" if INSTANCES[index][1] >= 12 else "1"  # large swarms: several agents per process
    done = run_swarm(lively_policy, test_set, tmp_path / "swarm", ros_env, "--agents-per-process", per_process)
    assert done.returncode == 0, done.stdout + done.stderr
    run_eval_trace(lively_policy, test_set, tmp_path / "eval.jsonl")
    swarm = read_trace(tmp_path / "swarm" / "trace.jsonl")
    expected = read_trace(tmp_path / "eval.jsonl")
    assert len(swarm) == len(expected) > 0
    for got, want in zip(swarm, expected, strict=True):
        assert got == want, f"step {want['step']} differs"
    summary = json.loads((tmp_path / "swarm" / "summary.json").read_text())
    trace_requests = sum(len(r["requests"]) for r in swarm)
    assert summary["requests"] == trace_requests == summary["trace_requests"]
    assert summary["timeouts"] == 0 and summary["lost_agents"] == []
    if INSTANCES[index][1] >= 4:
        assert trace_requests > 0, "the lively policy should communicate"


def test_rr_n2_sends_more_requests_than_dcc(lively_policy: Path, instance_files: list[Path],
                                            ros_env: dict[str, str], tmp_path: Path) -> None:
    test_set = instance_files[7]
    for mode in ("rr-n2", "none"):
        done = run_swarm(lively_policy, test_set, tmp_path / mode, ros_env, "--comm-mode", mode)
        assert done.returncode == 0, done.stdout + done.stderr
        run_eval_trace(lively_policy, test_set, tmp_path / f"{mode}.jsonl", comm_mode=mode)
        assert read_trace(tmp_path / mode / "trace.jsonl") == read_trace(tmp_path / f"{mode}.jsonl")
    rr = json.loads((tmp_path / "rr-n2" / "summary.json").read_text())
    none = json.loads((tmp_path / "none" / "summary.json").read_text())
    assert none["requests"] == 0 and none["replies"] == 0
    assert rr["requests"] > 0 and rr["replies"] == rr["requests"]


def test_single_threaded_executor_gives_the_same_trace(lively_policy: Path, instance_files: list[Path],
                                                       ros_env: dict[str, str], tmp_path: Path) -> None:
    """`--executor single` (rclpy's SingleThreadedExecutor in every node) is the same protocol."""
    test_set = instance_files[6]
    done = run_swarm(lively_policy, test_set, tmp_path / "swarm", ros_env, "--executor", "single")
    assert done.returncode == 0, done.stdout + done.stderr
    run_eval_trace(lively_policy, test_set, tmp_path / "eval.jsonl")
    swarm = read_trace(tmp_path / "swarm" / "trace.jsonl")
    assert swarm == read_trace(tmp_path / "eval.jsonl")
    summary = json.loads((tmp_path / "swarm" / "summary.json").read_text())
    assert summary["requests"] == sum(len(r["requests"]) for r in swarm) > 0


def test_bad_agent_parameters_stop_the_node_with_a_clear_error(lively_policy: Path, ros_env: dict[str, str]) -> None:
    done = subprocess.run([str(BIN / "dcc_agent"), "--ros-args", "-p", "agent_ids:=9", "-p", "num_agents:=4",
                           "-p", f"policy:={lively_policy}"], env=ros_env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "agent id 9 out of range for num_agents=4" in done.stderr
    done = subprocess.run([str(BIN / "dcc_agent"), "--ros-args", "-p", "policy:=/nonexistent/policy.pt"],
                          env=ros_env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "/nonexistent/policy.pt" in done.stderr
    done = subprocess.run([str(BIN / "dcc_agent"), "--ros-args", "-p", "executor:=fast", "-p",
                           f"policy:={lively_policy}"], env=ros_env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "executor must be one of events, single, got 'fast'" in done.stderr
    done = subprocess.run([str(BIN / "dcc_monitor"), "--ros-args", "-p", "executor:=fast"], env=ros_env,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "dcc_monitor: executor must be one of events, single" in done.stderr


def test_launcher_reports_missing_policy(tmp_path: Path, instance_files: list[Path]) -> None:
    done = subprocess.run([str(BIN / "dcc-swarm"), "--policy", str(tmp_path / "nope.pt"), "--test-set",
                           str(instance_files[0]), "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert done.returncode == 2
    assert done.stderr.strip() == f"dcc-swarm: policy file {tmp_path / 'nope.pt'} does not exist"


def test_sigint_to_launcher_leaves_no_process_behind(lively_policy: Path, instance_files: list[Path],
                                                     ros_env: dict[str, str], tmp_path: Path) -> None:
    proc = subprocess.Popen([str(BIN / "dcc-swarm"), "--policy", str(lively_policy), "--test-set",
                             str(instance_files[6]), "--max-steps", "100000", "--out", str(tmp_path / "o")],
                            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    launcher = psutil.Process(proc.pid)
    deadline = time.monotonic() + 120
    trace = tmp_path / "o" / "trace.jsonl"
    while time.monotonic() < deadline and not (trace.exists() and trace.stat().st_size > 0):
        time.sleep(0.2)
    children = launcher.children(recursive=True)
    assert len(children) >= 10, "monitor, 8 agents and the simulator should be running"
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, out
    gone, alive = psutil.wait_procs(children, timeout=10)
    assert not alive, f"left behind: {[p.pid for p in alive]}"
    assert read_trace(tmp_path / "o" / "trace.jsonl"), "finished steps must be on disk"


def test_transport_profile_keeps_the_users_and_turns_localhost_into_subnet() -> None:
    from dcc_ros.transport import LOOPBACK_PROFILE, profile_env

    assert profile_env(LOOPBACK_PROFILE, {"FASTRTPS_DEFAULT_PROFILES_FILE": "/mine.xml"}) == {}
    assert profile_env(LOOPBACK_PROFILE, {}) == {"FASTRTPS_DEFAULT_PROFILES_FILE": str(LOOPBACK_PROFILE)}
    assert profile_env(LOOPBACK_PROFILE, {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}) == {
        "FASTRTPS_DEFAULT_PROFILES_FILE": str(LOOPBACK_PROFILE), "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}
    assert LOOPBACK_PROFILE.is_file()


def test_swarm_on_one_host_maps_no_shared_memory_even_under_localhost(lively_policy: Path, instance_files: list[Path],
                                                                     ros_env: dict[str, str], tmp_path: Path) -> None:
    """Fast DDS's SHM transport stays off, in the discovery servers too (a participant killed in its SHM port's
    creation blocks later ones, and a SIGKILLed one leaves its segment in /dev/shm)."""
    env = {k: v for k, v in ros_env.items() if k != "FASTRTPS_DEFAULT_PROFILES_FILE"}
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    proc = subprocess.Popen([str(BIN / "dcc-swarm"), "--policy", str(lively_policy), "--test-set",
                             str(instance_files[6]), "--max-steps", "100000", "--discovery", "server",
                             "--out", str(tmp_path / "o")],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        trace = tmp_path / "o" / "trace.jsonl"
        while time.monotonic() < deadline and not (trace.exists() and trace.stat().st_size > 0):
            time.sleep(0.2)
        assert read_trace(trace), "the swarm never stepped"
        nodes = [p for p in psutil.Process(proc.pid).children(recursive=True) if "--ros-args" in p.cmdline()
                 or p.name().startswith(("dcc_agent", "fast-discovery"))]
        assert len(nodes) >= 12, "two discovery servers, monitor, 8 agents and the simulator should be running"
        for node in nodes:
            shared = [m.path for m in node.memory_maps() if m.path.startswith("/dev/shm/fastrtps")]
            assert not shared, f"{node.cmdline()} maps {shared}"
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)


def test_real_robot_pose_path_matches_the_grid_path(lively_policy: Path, instance_files: list[Path],
                                                    ros_env: dict[str, str], tmp_path: Path) -> None:
    """Noisy simulated robots driving to their goal poses give the same episode as grid positions."""
    test_set = instance_files[4]
    grid = run_swarm(lively_policy, test_set, tmp_path / "grid", ros_env, "--max-steps", "10")
    robots = run_swarm(lively_policy, test_set, tmp_path / "robots", ros_env, "--max-steps", "10",
                       "--pose-source", "robots", "--fake-robots")
    assert grid.returncode == 0 and robots.returncode == 0, grid.stderr + robots.stderr
    assert read_trace(tmp_path / "robots" / "trace.jsonl") == read_trace(tmp_path / "grid" / "trace.jsonl")


def test_monitor_records_a_rosbag_with_every_request(lively_policy: Path, instance_files: list[Path],
                                                     ros_env: dict[str, str], tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    done = run_swarm(lively_policy, instance_files[6], tmp_path / "o", ros_env, "--bag", "--max-steps", "8")
    assert done.returncode == 0, done.stderr
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    store = get_typestore(Stores.ROS2_JAZZY)
    msg_dir = ROOT / "msg_schemas" / "msg"
    for name in ("Request", "Reply", "EpisodeStatus"):
        store.register(get_types_from_msg((msg_dir / f"{name}.msg").read_text(), f"dcc_msgs/msg/{name}"))
    requested = replies = 0
    with AnyReader([tmp_path / "o" / "bag"], default_typestore=store) as reader:
        for conn, _, raw in reader.messages():
            if conn.msgtype == "dcc_msgs/msg/Request":
                requested += bool(reader.deserialize(raw, conn.msgtype).requested)
            elif conn.msgtype == "dcc_msgs/msg/Reply":
                replies += 1
    assert requested == summary["requests"] > 0
    assert replies == summary["replies"]


@pytest.mark.parametrize("rescue_after", [None, "3"])
def test_shielded_swarm_trace_equals_shielded_in_process_rollout(rescue_after: str | None, lively_policy: Path,
                                                                   instance_files: list[Path],
                                                                   ros_env: dict[str, str], tmp_path: Path) -> None:
    """`--shield cs-pibt`: the agents' Q values travel in dcc_msgs/Action and the simulator applies CS-PIBT;
    the trace (proposed and applied actions) equals `dcc-eval --form per-agent --shield cs-pibt` line for line.
    With a short rescue-after the simulator also executes rescue plans, and they match too."""
    test_set = instance_files[8]  # 12 agents on 16x16: the lively policy's moves collide here
    shield = ["--shield", "cs-pibt"] + (["--shield-rescue-after", rescue_after] if rescue_after else [])
    swarm, record = shielded_swarm_equals_eval(lively_policy, test_set, shield, ros_env, tmp_path)
    if rescue_after:
        assert record["avg_shield_rescued_steps"] > 0, "the rescue should have run"
    assert all(r != -0.5 for line in swarm for r in line["rewards"]), "a shielded step never collides"


def shielded_swarm_equals_eval(policy: Path, test_set: Path, shield: list[str], ros_env: dict[str, str],
                               tmp_path: Path) -> tuple[list[dict], dict]:
    """Run the swarm and `dcc-eval --form per-agent` with the same shield flags; their traces must be equal line for
    line, and the shield must have changed some move. Returns (the swarm's trace, dcc-eval's JSON record)."""
    done = run_swarm(policy, test_set, tmp_path / "swarm", ros_env, "--agents-per-process", "4", *shield)
    assert done.returncode == 0, done.stdout + done.stderr
    run_eval_trace(policy, test_set, tmp_path / "eval.jsonl", None, MAX_STEPS, *shield,
                   "--json", str(tmp_path / "eval.json"))
    swarm = read_trace(tmp_path / "swarm" / "trace.jsonl")
    expected = read_trace(tmp_path / "eval.jsonl")
    assert len(swarm) == len(expected) > 0
    for got, want in zip(swarm, expected, strict=True):
        assert got == want, f"step {want['step']} differs"
    assert any(line["proposed"] != line["actions"] for line in swarm), "the shield should have changed a move"
    record = json.loads((tmp_path / "eval.json").read_text())
    return swarm, record[0] if isinstance(record, list) else record


@pytest.mark.parametrize(("index", "rescue_after"), [(8, None), (9, None), (8, "3")])
def test_distributed_shield_swarm_trace_equals_in_process_rollout(index: int, rescue_after: str | None,
                                                                    lively_policy: Path, instance_files: list[Path],
                                                                    ros_env: dict[str, str], tmp_path: Path) -> None:
    """`--shield distributed`: the agents agree on their moves over the shield topic, the simulator only applies
    and audits them; the trace equals `dcc-eval --form per-agent --shield distributed` line for line, nothing
    conflicts, and the agents' shield traffic reaches summary.json. With a short rescue-after, agents also lead
    local rescue plans (plan messages to the agents in their field of view), and they match too."""
    test_set = instance_files[index]
    shield = ["--shield", "distributed"] + (["--shield-rescue-after", rescue_after] if rescue_after else [])
    _, record = shielded_swarm_equals_eval(lively_policy, test_set, shield, ros_env, tmp_path)
    summary = json.loads((tmp_path / "swarm" / "summary.json").read_text())
    assert summary["conflicts"] == record["conflicts"] == 0
    if rescue_after:
        assert record["avg_shield_local_plans"] > 0 and record["avg_shield_planned_agent_steps"] > 0
    assert summary["timeouts"] == 0
    assert summary["shield_messages_per_step"] > 0
    assert summary["shield_messages_per_step"] == pytest.approx(record["shield_messages_per_step"])
    assert summary["shield_bytes_per_step"] == pytest.approx(record["shield_bytes_per_step"])
    assert summary["shield_rounds_mean"] == pytest.approx(record["shield_rounds_mean"])
    # The monitor heard every shield message the agents say they sent.
    assert summary["monitor_shield_messages"] == round(summary["shield_messages_per_step"] * summary["steps"])

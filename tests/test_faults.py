"""The swarm under faults and hostile input: real processes over real DDS.

Set DCC_FAULT_REPORT=FILE to append each scenario's figures (one JSON line) for the README table
(`scripts/fault_report.sh`).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from dcc_core.data.trace import read_trace

from .conftest import BIN, make_test_set, run_eval_trace, run_swarm, swarm_command

PROCS = Path(__file__).parent / "ros_procs"
pytestmark = pytest.mark.ros
FAST = ("--step-deadline", "1.5", "--wait-timeout", "0.4", "--lost-after", "1")


def report(scenario: str, **figures: object) -> None:
    path = os.environ.get("DCC_FAULT_REPORT")
    if path:
        with open(path, "a") as fh:
            fh.write(json.dumps({"scenario": scenario, **figures}) + "\n")


@pytest.fixture(scope="module")
def eight_agents(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_test_set(tmp_path_factory.mktemp("faults"), 14, 8, 6)


def wait_for_steps(trace: Path, steps: int, timeout: float = 180) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if trace.exists() and sum(1 for _ in trace.open()) >= steps:
            return
        time.sleep(0.1)
    raise AssertionError(f"{trace} never reached {steps} steps")


def agent_process(launcher: subprocess.Popen, agent: int) -> psutil.Process:
    for child in psutil.Process(launcher.pid).children(recursive=True):
        # exec'd agent processes carry their ids in the command line, forked ones in their name
        if f"agent_ids:={agent}" in child.cmdline() or child.name() == f"dcc_agent_{agent}":
            return child
    raise AssertionError(f"no process hosts agent {agent}")


def kill_agent_mid_episode(policy: Path, test_set: Path, out: Path, env: dict[str, str], *extra: str,
                           steps: int = 40) -> dict:
    proc = subprocess.Popen(swarm_command(policy, test_set, out, "--max-steps", str(steps), *FAST, *extra), env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wait_for_steps(out / "trace.jsonl", 6)
    agent_process(proc, 3).send_signal(signal.SIGKILL)
    output, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, output
    return json.loads((out / "summary.json").read_text())


def test_sigkilled_agent_is_lost_and_the_episode_completes(lively_policy: Path, eight_agents: Path,
                                                           ros_env: dict[str, str], tmp_path: Path) -> None:
    summary = kill_agent_mid_episode(lively_policy, eight_agents, tmp_path / "o", ros_env)
    assert summary["steps"] == 40 or summary["success"]
    assert not summary["rejoined_agents"]
    assert [lost["agent"] for lost in summary["lost_agents"]] == [3]
    lost_step = summary["lost_agents"][0]["step"]
    assert lost_step >= 6
    trace = read_trace(tmp_path / "o" / "trace.jsonl")
    assert len(trace) == summary["steps"], "every finished step is on disk"
    # From the loss on, agent 3 stays put (an obstacle to the others).
    assert len({tuple(rec["positions"][3]) for rec in trace[lost_step + 1:]}) == 1
    assert all(rec["actions"][3] == 4 for rec in trace[lost_step:])
    report("agent SIGKILLed mid-episode", steps=summary["steps"], lost=summary["lost_agents"],
           timeouts=summary["timeouts"], step_ms_median=summary["step_time_ms"]["median"],
           step_ms_p95=summary["step_time_ms"]["p95"])


def test_killed_agent_is_respawned_and_rejoins(lively_policy: Path, eight_agents: Path, ros_env: dict[str, str],
                                               tmp_path: Path) -> None:
    out = tmp_path / "o"
    proc = subprocess.Popen(swarm_command(lively_policy, eight_agents, out, "--max-steps", "100000", *FAST,
                                          "--respawn"), env=ros_env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    wait_for_steps(out / "trace.jsonl", 6)
    agent_process(proc, 3).send_signal(signal.SIGKILL)
    # The launcher restarts it; the new process says when it has matched its peers again.
    log = out / "logs" / "dcc_agent_3.log"
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and log.read_text().count("endpoints matched") < 2:
        time.sleep(0.2)
    killed_at = sum(1 for _ in (out / "trace.jsonl").open())
    wait_for_steps(out / "trace.jsonl", killed_at + 5)
    proc.send_signal(signal.SIGINT)
    output, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, output
    assert "respawning dcc_agent_3" in output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["finished"] is False, "the interrupted episode still has its record"
    # Forked from the zygote, the new process is often back before the step deadline, so the simulator need not
    # have declared it lost; the launcher records the death and the restart either way.
    assert [(r["process"], r["agents"], r["exit"]) for r in summary["respawns"]] == [("dcc_agent_3", [3], -9)]
    lost = [entry for entry in summary["lost_agents"] if entry["agent"] == 3]
    back = [entry for entry in summary["rejoined_agents"] if entry["agent"] == 3]
    assert len(lost) == len(back) and all(b["step"] > lo["step"] for lo, b in zip(lost, back, strict=True))
    trace = read_trace(out / "trace.jsonl")
    assert len(trace) == summary["steps"]
    assert any(rec["actions"][3] != 4 for rec in trace[killed_at + 2:]), "the respawned agent acts again"
    report("agent SIGKILLed and respawned", steps=summary["steps"], lost=lost, rejoined=back,
           timeouts=summary["timeouts"], step_ms_median=summary["step_time_ms"]["median"])


def discovery_server(launcher: subprocess.Popen, k: int) -> psutil.Process:
    for child in psutil.Process(launcher.pid).children():
        cmd = child.cmdline()
        if cmd and cmd[0].endswith("fast-discovery-server") and cmd[cmd.index("-i") + 1] == str(k):
            return child
    raise AssertionError(f"no discovery server {k}")


def respawned_agent_matches(out: Path, agent: int, timeout: float = 60) -> bool:
    log = out / "logs" / f"dcc_agent_{agent}.log"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and log.read_text().count("endpoints matched") < 2:
        time.sleep(0.2)
    return log.read_text().count("endpoints matched") == 2


def restarted_server(launcher: subprocess.Popen, k: int, old_pid: int, timeout: float = 30) -> bool:
    """Server k runs again in a new process (the launcher waits out the clients' lease on the dead one first)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if discovery_server(launcher, k).pid != old_pid:
                return True
        except (AssertionError, psutil.Error):
            pass
        time.sleep(0.2)
    return False


def test_swarm_discovery_has_no_single_point_of_failure(lively_policy: Path, eight_agents: Path,
                                                        ros_env: dict[str, str], tmp_path: Path) -> None:
    """dcc-swarm runs two discovery servers: an agent respawned while one is frozen rejoins through the other,
    and a server that dies is started again while the swarm goes on."""
    out = tmp_path / "o"
    proc = subprocess.Popen(swarm_command(lively_policy, eight_agents, out, "--max-steps", "100000", *FAST,
                                          "--respawn", "--discovery", "server"), env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    trace = out / "trace.jsonl"
    wait_for_steps(trace, 6)
    frozen = discovery_server(proc, 0)
    frozen.suspend()  # alive to the launcher, deaf to everyone: only server 1 answers
    try:
        agent_process(proc, 3).send_signal(signal.SIGKILL)
        assert respawned_agent_matches(out, 3, timeout=120), "the respawned agent found its peers"
        rejoined_at = sum(1 for _ in trace.open())
        wait_for_steps(trace, rejoined_at + 5)
    finally:
        frozen.resume()
    killed = discovery_server(proc, 1)
    killed.send_signal(signal.SIGKILL)
    killed.wait(timeout=10)
    assert restarted_server(proc, 1, killed.pid), "the launcher started server 1 again"
    stepped = sum(1 for _ in trace.open())
    wait_for_steps(trace, stepped + 5)
    proc.send_signal(signal.SIGINT)
    output, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, output
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["discovery_servers"]) == 2 and summary["discovery"] == "server"
    assert [(r["process"], r["exit"]) for r in summary["discovery_restarts"]] == [("discovery_server_1", -9)]
    assert [(r["process"], r["exit"]) for r in summary["respawns"]] == [("dcc_agent_3", -9)]
    records = read_trace(trace)
    assert any(rec["actions"][3] != 4 for rec in records[rejoined_at:]), "the respawned agent acts again"
    report("discovery server frozen, agent respawned; other server killed", steps=summary["steps"],
           timeouts=summary["timeouts"])


def test_agent_respawned_after_both_discovery_servers_restarted_rejoins(lively_policy: Path, eight_agents: Path,
                                                                       ros_env: dict[str, str],
                                                                       tmp_path: Path) -> None:
    """Each server SIGKILLed in turn and started again by the launcher: the clients announce themselves to the
    fresh servers, so an agent respawned afterwards still finds all its peers."""
    out = tmp_path / "o"
    proc = subprocess.Popen(swarm_command(lively_policy, eight_agents, out, "--max-steps", "100000", *FAST,
                                          "--respawn", "--discovery", "server"), env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    trace = out / "trace.jsonl"
    try:
        wait_for_steps(trace, 6)
        for k in (1, 0):
            killed = discovery_server(proc, k)
            killed.send_signal(signal.SIGKILL)
            killed.wait(timeout=10)
            assert restarted_server(proc, k, killed.pid), f"the launcher started server {k} again"
            time.sleep(3.0)  # the fresh server takes the clients' announcements
        agent_process(proc, 5).send_signal(signal.SIGKILL)
        assert respawned_agent_matches(out, 5), "the agent respawned after both restarts found its peers"
        rejoined_at = sum(1 for _ in trace.open())
        # It acts again (a lost agent's missing action is a stay): steps are fast here, so wait for a move.
        def moved() -> bool:
            lines = [line for line in trace.read_text().splitlines(keepends=True)[rejoined_at:] if line.endswith("\n")]
            return any(json.loads(line)["actions"][5] != 4 for line in lines)

        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not moved():
            time.sleep(0.5)
        acted = moved()
    finally:
        proc.send_signal(signal.SIGINT)
        output, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, output
    assert acted, "the respawned agent acts again"


def test_restarted_simulator_starts_a_new_episode(lively_policy: Path, eight_agents: Path,
                                                  ros_env: dict[str, str], tmp_path: Path) -> None:
    """Agents outlive a simulator restart: new episode id, fresh hidden state, nothing from the old one."""
    py = str(BIN / "python")
    agents = subprocess.Popen([py, "-m", "dcc_ros.agent_node", "--ros-args", "-p", "agent_ids:=0-7",
                               "-p", "num_agents:=8", "-p", f"policy:={lively_policy}"], env=ros_env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        results = []
        for run in (1, 2):
            trace, result = tmp_path / f"trace{run}.jsonl", tmp_path / f"result{run}.jsonl"
            sim = subprocess.run([py, "-m", "dcc_ros.sim_node", "--ros-args", "-p", f"test_set:={eight_agents}",
                                  "-p", "max_steps:=12", "-p", f"trace_path:={trace}", "-p", f"result_path:={result}"],
                                 env=ros_env, capture_output=True, text=True, timeout=180)
            assert sim.returncode == 0, sim.stderr
            results.append(json.loads(result.read_text()))
        assert results[0]["episode_id"] != results[1]["episode_id"]
        assert read_trace(tmp_path / "trace1.jsonl") == read_trace(tmp_path / "trace2.jsonl")
        assert results[1]["missing_actions"] == 0 and results[1]["agent_timeouts"] == 0
    finally:
        agents.send_signal(signal.SIGINT)
        agents.communicate(timeout=30)
    report("simulator restarted", episodes=2, identical_traces=True)


def test_ten_percent_message_loss_never_deadlocks(lively_policy: Path, eight_agents: Path,
                                                  ros_env: dict[str, str], tmp_path: Path) -> None:
    wait = 0.4
    done = run_swarm(lively_policy, eight_agents, tmp_path / "o", ros_env, "--max-steps", "30",
                     "--inject-drop-rate", "0.1", "--wait-timeout", str(wait))
    assert done.returncode == 0, done.stdout + done.stderr
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["steps"] == 30 or summary["success"]
    assert summary["agent_wait_timeouts"] > 0, "lost messages must show up as counted timeouts"
    assert summary["missing_actions"] == 0, "bounded waits keep every agent inside the step deadline"
    # Two bounded waits per step at most, plus compute and transport slack.
    assert summary["step_time_ms"]["p95"] < (2 * wait + 1.0) * 1e3
    report("10% loss on requests and replies", steps=summary["steps"], timeouts=summary["agent_wait_timeouts"],
           step_ms_median=summary["step_time_ms"]["median"], step_ms_p95=summary["step_time_ms"]["p95"])


def test_fuzzing_node_changes_nothing(lively_policy: Path, eight_agents: Path, ros_env: dict[str, str],
                                      tmp_path: Path) -> None:
    # Long enough for the flood to reach 1000 messages while the episode runs: forked agents step fast.
    steps = 96
    out = tmp_path / "o"
    swarm = subprocess.Popen(swarm_command(lively_policy, eight_agents, out, "--max-steps", str(steps)), env=ros_env,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    fuzzer = subprocess.Popen([str(BIN / "python"), str(PROCS / "fuzzer.py"), "8", "3000"], env=ros_env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    output, _ = swarm.communicate(timeout=400)
    fuzz_out, fuzz_err = fuzzer.communicate(timeout=120)
    assert swarm.returncode == 0, output
    assert fuzzer.returncode == 0, fuzz_err
    sent = json.loads(fuzz_out.strip().splitlines()[-1])
    assert sent["sent"] >= 1000, sent
    run_eval_trace(lively_policy, eight_agents, tmp_path / "clean.jsonl", max_steps=steps)
    assert read_trace(out / "trace.jsonl") == read_trace(tmp_path / "clean.jsonl")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["requests"] == sum(len(r["requests"]) for r in read_trace(out / "trace.jsonl"))
    dropped = 0
    for log in (out / "logs").glob("dcc_agent_*.log"):
        for line in log.read_text().splitlines():
            if ": dropped {" in line:
                dropped += sum(json.loads(line.split("dropped ", 1)[1].replace("'", '"')).values())
    dropped += sum(summary["dropped"].values())
    assert dropped > 0
    report("fuzzing node", tried=sent["sent"], by_kind=sent["by_kind"], rejected_by_agents_and_sim=dropped,
           trace_identical=True, step_ms_median=summary["step_time_ms"]["median"])


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))


@pytest.fixture(scope="module")
def sixteen_agents(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_test_set(tmp_path_factory.mktemp("faults16"), 16, 16, 8)


def test_distributed_shield_under_loss_and_a_sigkill_never_conflicts(lively_policy: Path, sixteen_agents: Path,
                                                                     ros_env: dict[str, str], tmp_path: Path) -> None:
    """16 agent processes agreeing on their moves themselves, 10 % of every agent's incoming messages (DCC's and
    the shield's) dropped and agent 3 SIGKILLed at step 6: the simulator's audit finds no conflict, every step is
    on disk, and the dead agent stands still from its loss on."""
    out = tmp_path / "o"
    # The step deadline covers DCC's two bounded waits and the shield's four rounds (0.4 s each at most).
    summary = kill_agent_mid_episode(lively_policy, sixteen_agents, out, ros_env, "--shield", "distributed",
                                     "--inject-drop-rate", "0.1", "--shield-timeout", "0.4", "--step-deadline", "4",
                                     steps=30)
    assert summary["conflicts"] == 0
    assert summary["steps"] == 30 or summary["success"]
    assert [lost["agent"] for lost in summary["lost_agents"]] == [3]
    trace = read_trace(out / "trace.jsonl")
    assert len(trace) == summary["steps"]
    assert all(r != -0.5 for rec in trace for r in rec["rewards"]), "an agreed move never collides"
    assert all(rec["actions"][3] == 4 for rec in trace[summary["lost_agents"][0]["step"]:])
    assert summary["agent_wait_timeouts"] > 0 and summary["shield_messages_per_step"] > 0
    report("distributed shield, 10% loss and a SIGKILL, 16 processes", steps=summary["steps"],
           conflicts=summary["conflicts"], step_ms_median=summary["step_time_ms"]["median"],
           step_ms_p95=summary["step_time_ms"]["p95"])


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_ends_a_node_between_callbacks(signum: int, ros_env: dict[str, str], tmp_path: Path) -> None:
    """Ctrl-C or SIGTERM while a callback runs: the callback finishes (its publish too), then the node closes. A
    callback cut off mid-way is a simulator step half applied: its trace line written, its record not."""
    proc = subprocess.Popen([sys.executable, str(PROCS / "busy_node.py"), str(tmp_path)], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 60
    while not (tmp_path / "started").exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
    assert (tmp_path / "started").exists(), proc.communicate(timeout=10)[0]
    proc.send_signal(signum)
    output = proc.communicate(timeout=30)[0]
    assert proc.returncode == 0, output
    assert (tmp_path / "finished").exists() and (tmp_path / "closed").exists(), output
    assert "Exception" not in output, output

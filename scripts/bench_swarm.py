#!/usr/bin/env python
"""Benchmark the decentralized swarm against the in-process per-agent rollout of the same policy.

For each N (agent processes, one instance each, the project's 40x40 test set case 0) and comm mode:
median / p95 wall time per step, start-up time until every peer is matched, memory per agent process
(PSS, sampled while the episode runs), requests / messages / bytes per step; and, in the same run, the
in-process per-agent rollout (`dcc-eval --form per-agent`) of the same policy and instance as the
baseline. CPU is compared per agent-step: the agent processes' CPU (sampled while the episode runs) against
the in-process policy calls' CPU. The messaging floor replays each run's episode with agents that run no
policy (`dcc_ros.bench.floor`): the same protocol, messages, sizes and counts. Prints a markdown table and writes
it (and the JSON rows) next to --out.

    .venv/bin/python scripts/bench_swarm.py --agents 4 8 16 32 64 --modes dcc rr-n2 --max-steps 64
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT / ".venv" / "bin"


ROLES = {"dcc_ros.agent_node": "agents", "dcc_ros.sim_node": "sim", "dcc_ros.monitor_node": "monitor"}


def role_of(child: psutil.Process) -> str | None:
    """agents / sim / monitor; agent processes forked by the zygote are told by their name (dcc_agent...)."""
    if child.name().startswith("dcc_agent"):
        return "agents"
    cmd = " ".join(child.cmdline())
    return next((r for key, r in ROLES.items() if key in cmd), None)


def sample_children(root_pid: int, trace: Path, stop: threading.Event, pss: dict[int, float],
                    cpu: list[tuple[int, dict[str, float]]]) -> None:
    """Peak PSS (MiB) of every agent process under the launcher, and (steps done, CPU seconds per role)
    samples every 50 ms, so that the CPU cost of a step can be told apart from start-up and shutdown. The
    process list is scanned once a second and PSS (smaps, costly to read) every 2 s; a process that has
    exited keeps its last CPU reading."""
    try:
        launcher = psutil.Process(root_pid)
    except psutil.NoSuchProcess:
        return
    procs: dict[int, tuple[psutil.Process, str]] = {}
    seen: dict[int, float] = {}
    last_scan = last_pss = 0.0
    while not stop.is_set():
        now = time.monotonic()
        try:
            if now - last_scan >= 1.0:
                last_scan = now
                for child in launcher.children(recursive=True):
                    if child.pid not in procs and (role := role_of(child)) is not None:
                        procs[child.pid] = (child, role)
            read_pss, last_pss = now - last_pss >= 2.0, now if now - last_pss >= 2.0 else last_pss
            roles: dict[str, float] = {}
            for pid, (child, role) in procs.items():
                try:
                    t = child.cpu_times()
                    seen[pid] = t.user + t.system
                    if role == "agents" and read_pss:
                        pss[pid] = max(pss.get(pid, 0.0), child.memory_full_info().pss / 2**20)
                except (psutil.NoSuchProcess, psutil.AccessDenied):
                    pass
                roles[role] = roles.get(role, 0.0) + seen.get(pid, 0.0)
            steps = sum(1 for _ in trace.open()) if trace.exists() else 0
            cpu.append((steps, roles))
        except (psutil.NoSuchProcess, psutil.AccessDenied, OSError):
            pass
        stop.wait(0.05)


def cpu_ms_per_step(samples: list[tuple[int, dict[str, float]]]) -> dict[str, float]:
    """CPU milliseconds per step of each role between the first sample past step 2 and the first sample
    that saw the last step written."""
    running = [(n, r) for n, r in samples if n >= 2 and set(r) == set(ROLES.values())]
    if len(running) < 2:
        return {}
    last = max(n for n, _ in running)
    (n0, r0), (n1, r1) = running[0], next((n, r) for n, r in running if n == last)
    if n1 <= n0:
        return {}
    return {role: round((r1[role] - r0[role]) * 1e3 / (n1 - n0), 1) for role in r0}


def run_swarm(policy: Path, test_set: Path, mode: str, max_steps: int, per_process: int, executor: str,
              shared: str, qos: str, out: Path, env: dict[str, str], discovery: str = "auto",
              spawn: str = "fork", keep_trace: Path | None = None, episodes: int = 1,
              failed_logs: Path | None = None) -> dict:
    """One dcc-swarm episode; `policy` may be a recorded trace (the messaging floor, `dcc_ros.bench.floor`). The logs of
    a start that never matched are copied to a new folder in `failed_logs`."""
    cmd = [str(BIN / "dcc-swarm"), "--policy", str(policy), "--test-set", str(test_set), "--case", "0",
           "--comm-mode", mode, "--max-steps", str(max_steps), "--agents-per-process", str(per_process),
           "--executor", executor, "--shared-weights" if shared == "on" else "--no-shared-weights",
           "--discovery", discovery, "--spawn", spawn, "--episodes", str(episodes),
           "--out", str(out), "--quiet", "--start-timeout", "180"] + (["--best-effort"] if qos == "best-effort" else [])
    if policy.suffix == ".jsonl":  # a recorded trace: agents that replay it
        cmd += ["--agent-main", "dcc_ros.bench.floor"]
    for attempt in range(2):  # a start that never matched on the shared machine is tried once more
        try:
            return _run_swarm_once(cmd, out, env, keep_trace)
        except RuntimeError as err:
            if attempt or "never started" not in str(err):
                raise
            if failed_logs is not None and (out / "logs").is_dir():
                failed_logs.mkdir(parents=True, exist_ok=True)
                kept = Path(tempfile.mkdtemp(prefix=f"{test_set.stem}_", dir=failed_logs))
                shutil.copytree(out / "logs", kept / "logs")
                err = RuntimeError(f"{err} (logs kept in {kept})")
            print(f"bench_swarm: {err}; trying again", file=sys.stderr, flush=True)
            shutil.rmtree(out, ignore_errors=True)
    raise AssertionError("unreachable")


def _run_swarm_once(cmd: list[str], out: Path, env: dict[str, str], keep_trace: Path | None) -> dict:
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    stop, pss, cpu = threading.Event(), {}, []
    sampler = threading.Thread(target=sample_children, args=(proc.pid, out / "trace.jsonl", stop, pss, cpu),
                               daemon=True)
    sampler.start()
    output, _ = proc.communicate(timeout=1800)
    stop.set()
    sampler.join()
    if proc.returncode != 0:
        raise RuntimeError(f"dcc-swarm failed ({proc.returncode}): {output[-2000:]}")
    summary = json.loads((out / "summary.json").read_text())
    steps = max(summary["steps"], 1)
    if keep_trace is not None:
        shutil.copyfile(out / "trace.jsonl", keep_trace)
    n_agents = len(json.loads((out / "trace.jsonl").open().readline())["positions"])
    cpu_steps = cpu_ms_per_step(cpu)
    return {"success": summary["success"], "steps": summary["steps"],
            "step_ms_median": summary["step_time_ms"]["median"], "step_ms_p95": summary["step_time_ms"]["p95"],
            "matched_after_s": summary.get("start_wait_s", 0.0), "wall_s": round(time.monotonic() - t0, 1),
            "discovery": summary.get("discovery", ""), "start_phases": summary.get("start_phases", {}),
            "agents_up_s": agents_up_s(out / "logs"),
            "pss_mib_per_agent_process": round(statistics.median(pss.values()), 1) if pss else None,
            "requests_per_step": round(summary["requests"] / steps, 2),
            "messages_per_step": round(summary["messages"] / steps, 2),
            "bytes_per_step": round(summary["bytes"] / steps, 1), "timeouts": summary["timeouts"],
            "cpu_ms_per_step": cpu_steps,
            "agents_cpu_ms_per_agent_step": (round(cpu_steps["agents"] / n_agents, 3) if "agents" in cpu_steps
                                             else None)}


def agents_up_s(logs: Path) -> float | None:
    """Seconds from the simulator's start until the last agent process had its policy loaded (from the ROS log
    time stamps): the process-start part of the start, before any discovery of the agents' own endpoints."""
    def stamp(path: Path, text: str) -> float | None:
        for line in path.read_text(errors="replace").splitlines():
            if text in line and line.startswith("[INFO] ["):
                return float(line.split("[")[2].split("]")[0])
        return None

    sim = stamp(logs / "sim.log", "waiting for the agents")
    ups = [stamp(p, "ready (") for p in logs.glob("dcc_agent*.log")]
    if sim is None or not ups or None in ups:
        return None
    return round(max(ups) - sim, 2)


def in_process(policy_path: Path, test_set: Path, mode: str, max_steps: int) -> tuple[float, float]:
    """The in-process per-agent rollout (one thread), same policy and instance: median wall ms per step (every
    agent's propose / answer / decide with messages routed in memory, plus the world step), and the policy's
    CPU ms per agent-step (the per-agent calls alone, summed over the episode, over agents x steps)."""
    import torch

    from dcc_core.data import testsets
    from dcc_core.policy import configure_determinism, load_policy
    from dcc_core.world.mapf import MAPFWorld

    configure_determinism(1)
    policy = load_policy(policy_path)
    for _ in range(2):  # the first pass warms TorchScript up, as every agent is before its first step
        world = MAPFWorld(*testsets.load(test_set)[0], max_steps=max_steps)
        hidden = torch.zeros(world.num_agents, int(policy.hidden_size))
        times, policy_cpu = _rollout(policy, world, hidden, mode)
    return statistics.median(times), policy_cpu * 1e3 / (len(times) * world.num_agents)


def _rollout(policy, world, hidden, mode: str) -> tuple[list[float], float]:  # noqa: ANN001
    import torch

    from dcc_core.policy import per_agent_step

    times, policy_cpu = [], 0.0
    with torch.no_grad():
        while not world.done and world.t < world.max_steps:
            t0 = time.perf_counter()
            obs, last = world.observe()
            c0 = time.process_time()
            actions, _, _, hidden = per_agent_step(policy, torch.from_numpy(obs).float(), torch.from_numpy(last),
                                                   torch.from_numpy(world.positions), hidden, mode)
            policy_cpu += time.process_time() - c0
            world.step(actions.numpy())
            times.append((time.perf_counter() - t0) * 1e3)
    return times, policy_cpu


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def median_of(runs: list[dict], key: str) -> float | None:
    values = [r[key] for r in runs if r.get(key) is not None]
    return round(statistics.median(values), 3) if values else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", type=Path, default=ROOT / "models" / "dcc_policy.pt")
    ap.add_argument("--agents", type=int, nargs="+", default=[4, 8, 16, 32, 64])
    ap.add_argument("--modes", nargs="+", default=["dcc", "rr-n2"])
    ap.add_argument("--max-steps", type=int, default=64)
    ap.add_argument("--map-size", type=int, default=40, choices=[40, 80], help="the test set's map side")
    ap.add_argument("--agents-per-process", type=int, default=1)
    ap.add_argument("--executors", nargs="+", default=["events"], choices=["events", "single"],
                    help="rclpy executors to compare (dcc-swarm --executor)")
    ap.add_argument("--shared-weights", nargs="+", default=["on"], choices=["on", "off"],
                    help="agent processes map one copy of the weights, or not (compare both: on off)")
    ap.add_argument("--qos", nargs="+", default=["reliable"], choices=["reliable", "best-effort"],
                    help="QoS reliability of the protocol topics to compare (dcc-swarm --best-effort)")
    ap.add_argument("--against-tree", type=Path, default=None,
                    help="a checkout of another revision (git worktree add DIR REV): alternate runs of its dcc_ros "
                         "and dcc_core packages with this tree's, same settings, and report both "
                         "(dcc_msgs: the installed one)")
    ap.add_argument("--discovery", nargs="+", default=["auto"], choices=["auto", "server", "simple"],
                    help="discovery modes to compare (dcc-swarm --discovery), e.g. server simple")
    ap.add_argument("--spawn", nargs="+", default=["fork"], choices=["fork", "exec"],
                    help="how agent processes start (dcc-swarm --spawn), e.g. fork exec")
    ap.add_argument("--runs", type=int, default=1, help="swarm runs per setting (the median is reported)")
    ap.add_argument("--floor-episodes", type=int, default=4,
                    help="episodes per floor run (a floor episode is short: more of them for the CPU samples)")
    ap.add_argument("--no-floor", dest="floor", action="store_false",
                    help="skip the messaging floor (after each swarm run, the same episode replayed by agents "
                         "without the policy: same messages, sizes and counts; dcc_ros.bench.floor)")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench_swarm")
    args = ap.parse_args()
    if not args.policy.is_file():
        print(f"bench_swarm: policy {args.policy} does not exist", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, ROS_DOMAIN_ID=os.environ.get("ROS_DOMAIN_ID", "42"))
    rows = []
    for n in args.agents:
        test_set = ROOT / "data" / "testsets" / f"{args.map_size}length_{n}agents_0.3density.pth.gz"
        for mode in args.modes:
            for executor, shared, qos, discovery, spawn in itertools.product(
                    args.executors, args.shared_weights, args.qos, args.discovery, args.spawn):
                trees = {"this tree": env}
                if args.against_tree is not None:
                    other = args.against_tree.resolve()
                    trees[str(args.against_tree)] = dict(env, PYTHONPATH=f"{other / 'dcc_ros'}:{other}")
                runs: dict[str, list[dict]] = {tree: [] for tree in trees}
                floors: dict[str, list[dict]] = {tree: [] for tree in trees}
                baselines: list[tuple[float, float]] = []
                for k in range(args.runs):
                    # The baseline before every run, median of all: one measurement taken while the machine is
                    # busy (the last run's processes still exiting) would skew every ratio.
                    baselines.append(in_process(args.policy, test_set, mode, args.max_steps))
                    # Alternate the order, so that a drift of the machine's speed hits both trees alike.
                    for tree in (list(trees) if k % 2 == 0 else list(trees)[::-1]):
                        recorded = args.out / f"trace_{n}_{mode}_{len(rows)}_{list(trees).index(tree)}.jsonl"
                        setting = (mode, args.max_steps, args.agents_per_process, executor, shared, qos)
                        with tempfile.TemporaryDirectory() as tmp:
                            runs[tree].append(run_swarm(args.policy, test_set, *setting, Path(tmp) / "swarm",
                                                        trees[tree], discovery, spawn,
                                                        keep_trace=recorded if k == 0 else None,
                                                        failed_logs=args.out / "failed_starts"))
                        if args.floor and tree == "this tree":  # the same messages without the policy, right after
                            with tempfile.TemporaryDirectory() as tmp:
                                floors[tree].append(run_swarm(recorded, test_set, *setting, Path(tmp) / "swarm",
                                                              trees[tree], discovery, spawn,
                                                              episodes=args.floor_episodes))
                baseline = statistics.median(b[0] for b in baselines)
                policy_cpu = statistics.median(b[1] for b in baselines)
                for tree, tree_runs in runs.items():
                    swarm = sorted(tree_runs, key=lambda r: r["step_ms_median"])[len(tree_runs) // 2]
                    agents_cpu = median_of(tree_runs, "agents_cpu_ms_per_agent_step")
                    row = {"agents": n, "mode": mode, "executor": executor, "shared_weights": shared, "qos": qos,
                           "spawn": spawn, "tree": tree, **swarm, "in_process_ms_per_step": round(baseline, 2),
                           "ratio": round(swarm["step_ms_median"] / baseline, 2) if baseline else None,
                           "agents_cpu_ms_per_agent_step": agents_cpu,
                           "agents_cpu_ms_per_agent_step_runs": [r["agents_cpu_ms_per_agent_step"] for r in tree_runs],
                           "in_process_policy_cpu_ms_per_agent_step": round(policy_cpu, 3),
                           "cpu_ratio": round(agents_cpu / policy_cpu, 2) if agents_cpu and policy_cpu else None}
                    if floors[tree]:
                        floor_ms = statistics.median(r["step_ms_median"] for r in floors[tree])
                        floor_cpu = median_of(floors[tree], "agents_cpu_ms_per_agent_step")
                        row.update(floor_step_ms_median=floor_ms,
                                   floor_step_ms_p95=statistics.median(r["step_ms_p95"] for r in floors[tree]),
                                   floor_agents_cpu_ms_per_agent_step=floor_cpu,
                                   floor_messages_per_step=floors[tree][0]["messages_per_step"],
                                   floor_bytes_per_step=floors[tree][0]["bytes_per_step"],
                                   ratio_to_floor=round(swarm["step_ms_median"] / floor_ms, 2) if floor_ms else None)
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    header = ("| N | tree | mode | executor | shared weights | QoS | spawn | discovery | steps | step ms median | p95 "
              "| in-process ms | ratio "
              "| agents up after s | matched after s | PSS MiB/process | requests/step | messages/step | bytes/step "
              "| timeouts "
              "| CPU ms/step: agents / sim / monitor | agents' CPU ms / agent-step | in-process policy CPU ms / "
              "agent-step | CPU ratio | floor: step ms median / p95 | floor: agents' CPU ms / agent-step "
              "| ratio to floor |")
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for r in rows:
        lines.append(f"| {r['agents']} | {r['tree']} | {r['mode']} | {r['executor']} | {r['shared_weights']} "
                     f"| {r['qos']} | {r['spawn']} | {r['discovery']} "
                     f"| {r['steps']} "
                     f"| {r['step_ms_median']:.1f} "
                     f"| {r['step_ms_p95']:.1f} "
                     f"| {r['in_process_ms_per_step']:.1f} | {r['ratio']} | {r['agents_up_s']} "
                     f"| {r['matched_after_s']:.1f} "
                     f"| {r['pss_mib_per_agent_process']} | {r['requests_per_step']} | {r['messages_per_step']} "
                     f"| {r['bytes_per_step']} | {r['timeouts']} "
                     f"| {' / '.join(str(r['cpu_ms_per_step'].get(k, '-')) for k in ('agents', 'sim', 'monitor'))} "
                     f"| {r['agents_cpu_ms_per_agent_step']} | {r['in_process_policy_cpu_ms_per_agent_step']} "
                     f"| {r['cpu_ratio']} | {_ms(r.get('floor_step_ms_median'))} / {_ms(r.get('floor_step_ms_p95'))} "
                     f"| {r.get('floor_agents_cpu_ms_per_agent_step', '-')} | {r.get('ratio_to_floor', '-')} |")
    table = "\n".join(lines)
    print(table)
    (args.out / "bench_swarm.md").write_text(table + "\n")
    (args.out / "bench_swarm.json").write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

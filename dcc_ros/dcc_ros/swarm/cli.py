"""`dcc-swarm`: launch the simulator, N agent processes and the monitor; run episodes; summarise.

    dcc-swarm --policy models/dcc_policy.pt --test-set data/testsets/40length_8agents_0.3density.pth.gz \
              --case 0 --out out/demo
    dcc-swarm --policy P --map-size 20 --agents 8 --seed 1 --comm-mode rr-n2 --agents-per-process 4 --out D
    dcc-swarm --policy P --map random-32-32-20.map --scen random-32-32-20-random-1.scen --agents 8 16 --out D
    dcc-swarm --policy P --map lab.yaml --cell-size 0.5 --poses robots.yaml --pose-source robots --out D

Every child is a plain OS process (the PyPI ROS 2 wheels have no `ros2 launch`; `launch/swarm.launch.py`
does the same for machines that have it) configured through ROS parameter YAML files written into
`--out`. The simulator starts the episode only once every agent and its peers are matched. The launcher
prints one line per step, ends every child on completion or Ctrl-C (children also die with it, through
PR_SET_PDEATHSIG), and writes `summary.json` beside the simulator's `trace.jsonl` and the monitor's files.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sys
from pathlib import Path

from dcc_core.planning.shield import add_shield_arguments, shield_config
from dcc_core.policy.protocol import COMM_MODES
from dcc_ros.heap_stats import MALLOCS, malloc_env
from dcc_ros.keys import launch_key_env
from dcc_ros.params import AGENTS, MONITOR, SIM, load_defaults
from dcc_ros.progress import PROGRESS_MODES
from dcc_ros.runtime import EXECUTORS
from dcc_ros.swarm.plan import (
    DISCOVERY_ENV,
    SERVER_ABOVE,
    agents_here,
    discovery_plan,
    instance_size,
    transport_profile,
    write_params,
)
from dcc_ros.swarm.summary import read_start_failure, summarize, wait_for_monitor
from dcc_ros.swarm.supervise import Launcher
from dcc_ros.transport import LOOPBACK_PROFILE, PROFILES_ENV, UDP_PROFILE, profile_env


def build_parser() -> argparse.ArgumentParser:
    """The flags; those that set a node parameter default to its value in the defaults file (config/swarm.yaml)."""
    defaults = load_defaults()
    sim, monitor, agents = defaults[SIM], defaults[MONITOR], defaults[AGENTS]
    ap = argparse.ArgumentParser(prog="dcc-swarm", description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", required=True, help="TorchScript policy (.pt) or authors' state_dict (.pth)")
    ap.add_argument("--test-set", help="test-set file (.pth or .pth.gz)")
    ap.add_argument("--case", type=int, default=sim["case"], help="case index in --test-set")
    ap.add_argument("--map-size", type=int, default=sim["map_size"], help="random instance: map side")
    ap.add_argument("--agents", type=int, nargs="+", default=[sim["num_agents"]],
                    help="random instance or --map: number of agents (several: one run each, in OUT/<N>agents)")
    ap.add_argument("--map", help="a MovingAI .map (with --scen: its first N agents; else random agents) or a "
                    "nav2 map_server YAML (with --cell-size; agents from --poses or random)")
    ap.add_argument("--scen", help="with a MovingAI --map: the .scen file")
    ap.add_argument("--cell-size", type=float, help="with a nav2 --map: metres per grid cell (a whole multiple of "
                    "the map's resolution)")
    ap.add_argument("--poses", help="with a nav2 --map: YAML list of {start: [x, y], goal: [x, y]} in metres")
    ap.add_argument("--seed", type=int, default=sim["seed"], help="random instance: seed")
    ap.add_argument("--density", type=float, default=sim["density"], help="random instance: obstacle density")
    ap.add_argument("--comm-mode", choices=COMM_MODES, default=None,
                    help="override the policy file's comm mode")
    ap.add_argument("--agents-per-process", type=int, default=1, help="agent nodes hosted by one process")
    ap.add_argument("--episodes", type=int, default=sim["episodes"])
    ap.add_argument("--max-steps", type=int, default=sim["max_steps"], help="0: the paper's limit for the map size")
    ap.add_argument("--lifelong", action="store_true", help="lifelong MAPF: an agent on its goal gets its next one in "
                    "its Observation; the episode runs --max-steps steps (throughput in summary.json)")
    ap.add_argument("--tasks", default=sim["tasks"], help="with --lifelong: seeded (random free cells) or a task file")
    ap.add_argument("--task-seed", type=int, default=sim["task_seed"], help="with --tasks seeded: the seed")
    ap.add_argument("--step-deadline", type=float, default=sim["step_deadline_s"],
                    help="simulator's per-step deadline (s)")
    ap.add_argument("--wait-timeout", type=float, default=agents["request_timeout_s"],
                    help="agents' bounded wait per round (s)")
    ap.add_argument("--start-timeout", type=float, default=sim["start_timeout_s"],
                    help="give up if peers are not matched (s)")
    ap.add_argument("--lost-after", type=int, default=sim["lost_after_steps"],
                    help="missed steps before an agent is declared lost")
    ap.add_argument("--inject-drop-rate", type=float, default=agents["inject_drop_rate"],
                    help="fault injection: each agent drops this fraction of incoming requests and replies")
    ap.add_argument("--inject-delay", type=float, default=agents["inject_delay_s"],
                    help="fault injection: each agent delays incoming requests and replies by this many seconds")
    ap.add_argument("--best-effort", action="store_true", help="best-effort QoS on the protocol topics")
    ap.add_argument("--bag", action="store_true", help="record the protocol topics to OUT/bag (rosbag2)")
    ap.add_argument("--bag-storage", choices=["mcap", "sqlite3"], default=monitor["bag_storage"],
                    help="rosbag2 storage of --bag: mcap (Jazzy's default, Foxglove opens it) or sqlite3")
    ap.add_argument("--markers", action="store_true", help="agents publish visualization_msgs/MarkerArray")
    ap.add_argument("--respawn", action="store_true", help="restart agent processes that die")
    ap.add_argument("--pose-source", choices=["grid", "robots"], default=sim["pose_source"],
                    help="robots: cells come from /agent_i/pose (geometry_msgs/PoseStamped) of real robots")
    ap.add_argument("--fake-robots", action="store_true",
                    help="with --pose-source robots: also start dcc_fake_robots (simulated noisy robots)")
    add_shield_arguments(ap, default=sim["shield"])
    ap.add_argument("--shield-timeout", type=float, default=agents["shield_timeout_s"],
                    help="distributed: bounded wait of each shield round, seconds")
    ap.add_argument("--no-auth", action="store_true",
                    help="do not sign protocol messages (by default each run gets a fresh swarm key)")
    ap.add_argument("--swarm-key-file", default="", metavar="PATH",
                    help="sign with the key in this file (hex, mode 0600; the nodes read it, it stays out of their "
                         "environment): one key for several hosts")
    ap.add_argument("--malloc", choices=MALLOCS, default="jemalloc",
                    help="the allocator of every process started (jemalloc: Ray's, preloaded; it keeps the heap of a "
                         "node that runs for hours from fragmenting, docs/benchmarks.md#soak)")
    ap.add_argument("--executor", choices=list(EXECUTORS), default=sim["executor"],
                    help="rclpy executor of every node (events: the C++ EventsExecutor, cheaper per callback)")
    ap.add_argument("--shared-weights", action=argparse.BooleanOptionalAction, default=True,
                    help="agent processes map one copy of the policy weights (better use of the caches)")
    ap.add_argument("--discovery", choices=["auto", "server", "simple"], default="auto",
                    help="server: start Fast DDS discovery servers and make every node a client of each; simple: "
                         f"every participant discovers every other (O(N^2)); auto: server above {SERVER_ABOVE} "
                         "processes")
    ap.add_argument("--discovery-servers", type=int, default=2, metavar="K",
                    help="how many discovery servers to start on 127.0.0.1 (redundant: a node started while one is "
                         "down finds its peers through another; one that dies is started again)")
    ap.add_argument("--discovery-server", metavar="HOST:PORT[;HOST:PORT]", default="",
                    help="with --discovery server: use these running discovery servers (other hosts' swarm members "
                         "use them too; Fast DDS's list, a server's id its position) instead of starting some")
    ap.add_argument("--serve-discovery", action="store_true",
                    help="start the discovery servers of --discovery-server here, listening on their HOST:PORT")
    ap.add_argument("--agents-here", default="all", metavar="IDS",
                    help="which agents this launcher runs: all, none, or ids like 0-3,8 (a swarm across hosts runs "
                         "the rest on other hosts, each with its own dcc-swarm --no-sim)")
    ap.add_argument("--no-sim", action="store_true",
                    help="run no simulator or monitor here (another host does): only --agents-here, until the "
                         "simulator's status says the run ended")
    ap.add_argument("--spawn", choices=["fork", "exec"], default="fork",
                    help="fork: agent processes are forked from one parent that loaded torch and the policy once "
                         "(fast start, pages shared); exec: each agent process starts its own interpreter")
    # Benchmarks only (scripts/bench_swarm.py: dcc_ros.bench.floor, agents replaying a recorded run): the module
    # whose main hosts the agents, called as dcc_agent's is.
    ap.add_argument("--agent-main", default="dcc_ros.agent_node", help=argparse.SUPPRESS)
    ap.add_argument("--quiet", action="store_true", help="no per-step line (as --progress none)")
    ap.add_argument("--progress", choices=PROGRESS_MODES, default="auto",
                    help="per-step display: one live line (bar), a line per step (lines); auto: bar on a terminal")
    ap.add_argument("--out", required=True, help="output directory")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    counts = args.agents
    if len(counts) > 1 and (args.test_set or args.poses or args.episodes > 1):
        print("dcc-swarm: several --agents counts go with a random instance or --map, one episode each",
              file=sys.stderr)
        return 2
    if args.map is None and (args.scen or args.cell_size is not None or args.poses):
        print("dcc-swarm: --scen, --cell-size and --poses go with --map", file=sys.stderr)
        return 2
    if args.map and args.test_set:
        print("dcc-swarm: give --map or --test-set, not both", file=sys.stderr)
        return 2
    if len(counts) == 1:
        args.agents = counts[0]
        return run(args)
    code = 0
    for n in counts:  # the MovingAI convention: the same scenario's first N agents for increasing N
        one = argparse.Namespace(**{**vars(args), "agents": n, "out": str(Path(args.out) / f"{n}agents")})
        print(f"dcc-swarm: {n} agents -> {one.out}", flush=True)
        code = max(code, run(one))
        if code == 130:  # interrupted: stop the series
            break
    return code


def run(args: argparse.Namespace) -> int:
    """One swarm run of ``args`` (``args.agents`` one count)."""
    if not Path(args.policy).is_file():
        print(f"dcc-swarm: policy file {args.policy} does not exist", file=sys.stderr)
        return 2
    for kind, path in (("test set", args.test_set), ("map", args.map), ("scenario", args.scen),
                       ("poses file", args.poses)):
        if path and not Path(path).is_file():
            print(f"dcc-swarm: {kind} {path} does not exist", file=sys.stderr)
            return 2
    if args.agents_per_process < 1 or args.agents < 1 or args.episodes < 1:
        print("dcc-swarm: --agents, --agents-per-process and --episodes must be >= 1", file=sys.stderr)
        return 2
    try:
        shield_config(args)  # the shield flags' one check
    except ValueError as err:
        print(f"dcc-swarm: {err}", file=sys.stderr)
        return 2
    if args.shield_timeout <= 0:
        print(f"dcc-swarm: --shield-timeout must be > 0, got {args.shield_timeout}", file=sys.stderr)
        return 2
    if args.lifelong and args.max_steps < 1:
        print("dcc-swarm: --lifelong needs --max-steps N >= 1, the steps of the episode", file=sys.stderr)
        return 2
    if args.lifelong and args.tasks != "seeded":
        try:
            from dcc_core.world.tasks import TaskList

            TaskList(args.tasks)  # a bad file stops the run before anything starts
        except (ValueError, OSError) as err:
            print(f"dcc-swarm: {err}", file=sys.stderr)
            return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # A run into the folder of an earlier one replaces that run's outputs (its bag included: the writer refuses to
    # overwrite one).
    for stale in ("trace.jsonl", "sim_results.jsonl", "comm_steps.jsonl", "summary.json", "monitor_summary.json",
                  "comm_pairs.csv"):
        (out / stale).unlink(missing_ok=True)
    if args.bag and not args.no_sim:
        shutil.rmtree(out / "bag", ignore_errors=True)
    for old_log in (out / "logs").glob("*.log"):
        old_log.unlink()
    try:
        n = instance_size(args, out)
        agents_here(args.agents_here, n)  # checked here: a bad list stops the run before anything starts
    except (ValueError, FileNotFoundError) as err:
        print(f"dcc-swarm: {err}", file=sys.stderr)
        return 2
    files = write_params(out, args, n)
    try:
        env = malloc_env(dict(os.environ, PYTHONUNBUFFERED="1"), args.malloc)
    except ValueError as err:
        print(f"dcc-swarm: {err}", file=sys.stderr)
        return 2
    profile = transport_profile(args, n)
    if profile is not None:
        env.update(profile_env(profile, env))
    # The servers take their own profile from the participants' file when it is one of the stack's.
    ours = env.get(PROFILES_ENV) in (str(LOOPBACK_PROFILE), str(UDP_PROFILE))
    processes = -(-n // args.agents_per_process)
    try:
        discovery, server_address, server_argvs = discovery_plan(args, processes, env[PROFILES_ENV] if ours else None)
    except (ValueError, FileNotFoundError) as err:
        print(f"dcc-swarm: {err}", file=sys.stderr)
        return 2
    if discovery == "server":
        env[DISCOVERY_ENV] = server_address  # every participant is a client of the server
    else:
        env.pop(DISCOVERY_ENV, None)
    # A fresh key unless one is given (children inherit it; it is never written to disk), or a key file's path.
    try:
        key_env = launch_key_env(env, args.no_auth, args.swarm_key_file)
    except ValueError as err:
        print(f"dcc-swarm: {err}", file=sys.stderr)
        return 2
    for name, value in key_env.items():
        if value is None:
            env.pop(name, None)
        else:
            env[name] = value
    launcher = Launcher(args)

    def on_signal(signum: int, _frame: object) -> None:
        launcher.interrupted = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    where = f" at {server_address}" if server_address else ""
    print(f"dcc-swarm: {n} agents in {processes} processes, {discovery} discovery{where}; logs in {out / 'logs'}",
          flush=True)
    launcher.spawn_all(n, files, env, server_argvs)
    try:
        launcher.watch(env)
    finally:
        if not launcher.interrupted and not launcher.failure and not args.no_sim:
            wait_for_monitor(out, timeout_s=90.0)
        launcher.stop_all()
        shutil.rmtree(out / "weights", ignore_errors=True)  # the shared weights file (a copy of the policy's)
    summary = summarize(out, launcher.started)
    summary["discovery"] = discovery
    summary["discovery_servers"] = server_address.split(";") if server_address else []
    summary["discovery_restarts"] = launcher.discovery_restarts
    summary["respawns"] = launcher.respawns
    if not launcher.failure and not launcher.interrupted and not summary["episodes"] and not args.no_sim:
        launcher.failure = "the simulator ended without running an episode (see " + str(out / "logs" / "sim.log") + ")"
    if (report := read_start_failure(out)) is not None:
        summary["start_failure"] = report
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if launcher.failure:
        print(f"dcc-swarm: {launcher.failure}", file=sys.stderr)
        return 1
    if launcher.interrupted:
        print("dcc-swarm: interrupted; every child stopped; partial results in " + str(out), file=sys.stderr)
        return 130
    print(f"dcc-swarm: {'success' if summary['success'] else 'failure'} in {summary['steps']} steps, "
          f"{summary['requests']} requests, {summary['messages']} messages, {summary['bytes']} bytes, "
          f"step time median {summary['step_time_ms']['median']:.1f} ms -> {out / 'summary.json'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Supervision of a swarm's processes: start (exec'd, or forked from the warm zygote), watch the status, stop."""

from __future__ import annotations

import argparse
import json
import multiprocessing
import multiprocessing.forkserver
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from dcc_ros.heap_stats import PRELOAD_ENV
from dcc_ros.lifetime import die_with_parent
from dcc_ros.progress import EpisodeProgress
from dcc_ros.swarm.plan import DISCOVERY_ENV, SUPER_CLIENT_ENV, agents_here
from dcc_ros.swarm.summary import read_start_failure, start_failure_text
from dcc_ros.transport import SERVER_TRANSPORT_ENV

# The nice value of the processes that serve every participant, the discovery servers and the monitor: among 100+
# busy agent processes on 2 cores at the default priority a server's receive queue stood full (8 MiB, datagrams
# dropped) while they started.
SERVER_NICE = -10
SERVER_MIN_LIFE_S = 2.0  # a discovery server that exits sooner after its start cannot run: the launch fails
# A dead server is started again only after its clients' lease on it (4 s, config/fastdds_*.xml) ran out: back
# sooner, with the same GUID, the clients would take it for the old one and drop its announcements.
SERVER_RESTART_AFTER_S = 6.0


def _die_with_parent() -> None:
    """preexec_fn: the child gets SIGTERM when the launcher dies, even by SIGKILL (Linux)."""
    die_with_parent(signal.SIGTERM)
    os.setpgrp()  # Ctrl-C at the terminal reaches the launcher only; it ends the children in order


def _server_preexec() -> None:
    """preexec_fn of a discovery server or the monitor: as `_die_with_parent`, and ahead of the agents on the CPU
    where allowed."""
    _die_with_parent()
    try:
        os.setpriority(os.PRIO_PROCESS, 0, SERVER_NICE)
    except OSError:
        pass  # without CAP_SYS_NICE it runs at the launcher's priority


class ForkedProcess:
    """The `subprocess.Popen` face of an agent process forked by the zygote (see `dcc_ros.zygote`)."""

    def __init__(self, process: multiprocessing.process.BaseProcess) -> None:
        self.process = process
        self.pid = process.pid

    @property
    def returncode(self) -> int | None:
        return self.process.exitcode  # like Popen's: -N when a signal N ended it

    def poll(self) -> int | None:
        return self.process.exitcode

    def send_signal(self, signum: int) -> None:
        if self.process.exitcode is None:
            os.kill(self.pid, signum)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def wait(self, timeout: float | None = None) -> int:
        self.process.join(timeout)
        if self.process.exitcode is None:
            raise subprocess.TimeoutExpired(f"agent process {self.pid}", timeout or 0.0)
        return self.process.exitcode


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    agent_ids: list[int] = field(default_factory=list)
    proc: subprocess.Popen | None = None
    restarts: int = 0
    extra_env: dict[str, str] = field(default_factory=dict)  # this child's own additions to the swarm's env
    zygote: multiprocessing.context.BaseContext | None = None  # set: fork the agent from the warm zygote
    preexec: Callable[[], None] = _die_with_parent  # run in an exec'd child before it starts
    started_at: float = 0.0  # time.monotonic() of the latest start
    died_at: float | None = None  # when the launcher first saw it dead (a discovery server waits to restart)

    def start(self, env: dict[str, str]) -> None:
        self.started_at, self.died_at = time.monotonic(), None
        if self.zygote is not None:
            from dcc_ros.zygote import run_agent

            process = self.zygote.Process(target=run_agent, name=self.name, daemon=False,
                                          args=(self.argv[2:], {**env, **self.extra_env}, str(self.log_path),
                                                self.name))
            process.start()
            self.proc = ForkedProcess(process)
            return
        log = self.log_path.open("a")
        self.proc = subprocess.Popen(self.argv, stdout=log, stderr=subprocess.STDOUT, env={**env, **self.extra_env},
                                     preexec_fn=self.preexec)
        log.close()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def last_line(self) -> str:
        try:
            lines = [ln for ln in self.log_path.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        return lines[-1] if lines else ""


class Launcher:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.out = Path(args.out)
        self.started = time.monotonic()
        self.children: list[Child] = []
        self.interrupted = False
        self.failure: str | None = None
        self.episode_started = False
        self.discovery_servers: list[Child] = []  # the Fast DDS discovery servers this run started
        self.discovery_restarts: list[dict] = []  # a server that died, started again: which, and its exit
        self.sim_child: Child | None = None  # None: the simulator runs on another host (--no-sim)
        self.ended_episodes: set[int] = set()  # episodes the simulator's status reported ended
        self.sim_aborted = False
        self.last_step = -1  # the latest step the simulator's status reported
        # Agent processes restarted (--respawn): a forked one can be back before it misses a step, so the
        # simulator may never see it lost; the launcher records each death and restart here.
        self.respawns: list[dict] = []

    def spawn_all(self, n: int, files: dict[str, Path], env: dict[str, str],
                  server_argvs: list[list[str]] = ()) -> None:
        py = sys.executable
        logs = self.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        for k, argv in enumerate(server_argvs):  # the first keeps the single server's log name
            name = "discovery_server" + (f"_{k}" if k else "")
            self.discovery_servers.append(Child(name, argv, logs / f"{name}.log", extra_env=SERVER_TRANSPORT_ENV,
                                                preexec=_server_preexec))
            self.discovery_servers[-1].start(env)
        # With a discovery server, the monitor is a super client: it learns every endpoint, as `ros2 bag` would.
        monitor_env = {SUPER_CLIENT_ENV: "TRUE"} if env.get(DISCOVERY_ENV) else {}
        if not self.args.no_sim:
            # Ahead of the agents on the CPU too: it takes every agent's messages, and at its share among 32
            # busy agent processes on 2 cores it fell behind the swarm by whole episodes.
            self.children.append(Child("dcc_monitor", [py, "-m", "dcc_ros.monitor_node", "--ros-args",
                                                       "--params-file", str(files["dcc_monitor"])],
                                       logs / "monitor.log", extra_env=monitor_env, preexec=_server_preexec))
        if self.args.fake_robots and not self.args.no_sim:
            self.children.append(Child("dcc_fake_robots", [py, "-m", "dcc_ros.fake_robots", "--ros-args",
                                                           "--params-file", str(files["dcc_fake_robots"])],
                                       logs / "fake_robots.log"))
        here = agents_here(self.args.agents_here, n)
        zygote = self.make_zygote(env) if self.args.spawn == "fork" and here else None
        k = max(1, self.args.agents_per_process)
        for first in range(0, len(here), k):
            ids = here[first:first + k]
            name = f"dcc_agents_{ids[0]}" if len(ids) > 1 else f"dcc_agent_{ids[0]}"
            argv = [py, "-m", self.args.agent_main, "--ros-args", "-r", f"__node:=dcc_agent_host_{ids[0]}",
                    "--params-file", str(files["agents"]), "-p", f"agent_ids:={','.join(map(str, ids))}"]
            self.children.append(Child(name, argv, logs / f"{name}.log", agent_ids=ids, zygote=zygote))
        if not self.args.no_sim:
            self.sim_child = Child("dcc_sim", [py, "-m", "dcc_ros.sim_node", "--ros-args", "--params-file",
                                               str(files["dcc_sim"])], logs / "sim.log")
            self.children.append(self.sim_child)
        # The others first: they start while the zygote (if any) is still loading the policy.
        for child in sorted(self.children, key=lambda c: bool(c.agent_ids)):
            child.start(env)

    def make_zygote(self, env: dict[str, str]) -> multiprocessing.context.BaseContext:
        """multiprocessing's forkserver, preloaded with `dcc_ros.zygote`: it loads the policy once at its start."""
        from dcc_ros.zygote import ZYGOTE_ENV

        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["dcc_ros.zygote"])
        spec = {"policy": str(Path(self.args.policy).resolve()), "comm_mode": self.args.comm_mode or "",
                "shared_weights_dir": str(self.out / "weights") if self.args.shared_weights else ""}
        # The forkserver starts with this process's environment: what it needs from the swarm's goes there.
        os.environ[ZYGOTE_ENV] = json.dumps(spec)
        for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", PRELOAD_ENV):
            if name in env:
                os.environ[name] = env[name]
        multiprocessing.forkserver.ensure_running()  # it loads the policy while the other children start
        return ctx

    def watch(self, env: dict[str, str]) -> None:
        """Follow the episode status until the simulator ends; report failed children."""
        import rclpy
        from dcc_msgs.msg import EpisodeStatus
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        from dcc_ros.qos import LATCHED_QOS
        from dcc_ros.topics import STATUS_TOPIC

        if env.get(DISCOVERY_ENV):  # the launcher's own node finds the swarm through the same server
            os.environ[DISCOVERY_ENV] = env[DISCOVERY_ENV]
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node("dcc_swarm_launcher", start_parameter_services=False)
        progress = EpisodeProgress("none" if self.args.quiet else self.args.progress)

        def on_status(msg: EpisodeStatus) -> None:
            if msg.state != EpisodeStatus.STARTING:
                self.episode_started = True
                self.last_step = int(msg.step)
            if msg.state in (EpisodeStatus.SUCCEEDED, EpisodeStatus.TIMED_OUT):
                self.ended_episodes.add(msg.episode_id)
            elif msg.state == EpisodeStatus.ABORTED:
                self.sim_aborted = True
            if msg.state != EpisodeStatus.STARTING:
                progress.step(msg.episode_id, msg.step, msg.max_steps, msg.agents_on_goal, msg.num_agents,
                              msg.requests, msg.episode_requests, list(msg.lost_ids))

        node.create_subscription(EpisodeStatus, STATUS_TOPIC, on_status, LATCHED_QOS)
        executor = SingleThreadedExecutor()  # one status subscription: the plain executor is enough
        executor.add_node(node)
        try:
            while not self.interrupted:
                executor.spin_once(timeout_sec=0.1)
                progress.tick()
                if not self.keep_discovery_servers(env):
                    return
                sim = self.sim_child
                if sim is None:  # the simulator runs elsewhere: its status says when the run ends
                    if self.sim_aborted:
                        self.failure = "the simulator (on another host) gave up: the episode never started"
                        break
                    if len(self.ended_episodes) >= self.args.episodes:
                        break
                elif not sim.alive():
                    report = read_start_failure(self.out)
                    if report is not None:
                        self.failure = start_failure_text(report)
                    elif sim.proc is not None and sim.proc.returncode != 0:
                        self.failure = f"child dcc_sim failed (exit {sim.proc.returncode}): {sim.last_line()}"
                    break
                for child in self.children:
                    if child is sim:
                        continue
                    if child.alive() or child.proc is None:
                        continue
                    code = child.proc.returncode
                    if self.args.respawn and child.agent_ids and code != 2:
                        child.restarts += 1
                        print(f"respawning {child.name} (exit {code}, restart {child.restarts})", flush=True)
                        self.respawns.append({"process": child.name, "agents": child.agent_ids, "exit": code,
                                              "step": self.last_step})
                        child.start(env)
                        continue
                    if code == 2 or not child.agent_ids or not self.episode_started:
                        # Refused its parameters, or died before the episode: the swarm cannot run.
                        self.failure = f"child {child.name} failed (exit {code}): {child.last_line()}"
                        return
        finally:
            progress.close()
            node.destroy_node()
            rclpy.try_shutdown()

    def keep_discovery_servers(self, env: dict[str, str]) -> bool:
        """Start again a discovery server that died (the others served meanwhile); False, with the failure set,
        when one cannot run at all (it died within SERVER_MIN_LIFE_S of its start, e.g. its port is taken)."""
        for server in self.discovery_servers:
            if server.alive():
                continue
            code = server.proc.returncode
            if time.monotonic() - server.started_at < SERVER_MIN_LIFE_S:
                self.failure = f"the {server.name.replace('_', ' ')} failed (exit {code}): {server.last_line()}"
                return False
            if server.died_at is None:
                server.died_at = time.monotonic()
            if time.monotonic() - server.died_at < SERVER_RESTART_AFTER_S:  # until every client saw it gone
                continue
            print(f"restarting {server.name} (exit {code})", flush=True)
            self.discovery_restarts.append({"process": server.name, "exit": code, "step": self.last_step})
            server.restarts += 1
            server.start(env)
        return True

    def stop_all(self, grace_s: float = 5.0) -> None:
        # The monitor last, so it counts every message the agents still send.
        order = [c for c in self.children if c.agent_ids] + [c for c in self.children if not c.agent_ids]
        for batch in (order[:-2], order[-2:], self.discovery_servers):  # the servers after everyone they serve
            for child in batch:
                if child.alive():
                    child.proc.send_signal(signal.SIGINT)
            deadline = time.monotonic() + grace_s
            for child in batch:
                if child.proc is None:
                    continue
                try:
                    child.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    child.proc.kill()
                    child.proc.wait()

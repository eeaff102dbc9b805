"""A soak run: one swarm for a given wall time under faults from a seeded schedule, and the invariants it keeps.

    .venv/bin/python scripts/soak.py --agents 32 --minutes 60 --seed 1 --out out/soak32

The swarm is composed from `dcc-swarm` processes exactly as one swarm across hosts is: two Fast DDS discovery
servers (redundant: every participant is a client of both through ROS_DISCOVERY_SERVER), one launcher for the
simulator and the monitor (`--agents-here none`, episodes back to back), one for the agent processes
(`--no-sim --respawn`), all sharing one swarm key. A simulator or monitor restart is a SIGKILL of that process:
its launcher stops the other and exits, and the soak starts a fresh one (a new segment of the trace, in
OUT/sim/seg_<k>). The faults, one every `--fault-every` seconds, drawn from `--seed` (the kinds in shuffled
rounds, but discovery-server and launcher kills `--discovery-kills` / `--launcher-kills` times, evenly spread):

- agent_kill: SIGKILL of a random agent process (the launcher respawns it);
- agent_stop: SIGSTOP of an agent process for a few seconds, then SIGCONT (a stalled robot);
- sim_restart, monitor_restart: SIGKILL of the simulator or of the monitor (the soak restarts their launcher);
- discovery_kill: SIGKILL of one discovery server; while it is down an agent is SIGKILLed (its respawn must
  rejoin through the other server); the server is started again afterwards;
- launcher_kill: SIGKILL of the agents' launcher itself: every process it started must be gone within its bound,
  and a second launcher on the same machine must start cleanly and the swarm step again;
- loss, delay: a burst of loss (up to 20 %) or delay on every agent's incoming protocol messages, through the
  file DCC_FAULT_CONTROL names, which every agent reads again when it changes (`dcc_ros.agent_node`).

Written to OUT: `faults.jsonl` (what, when, which process, as it happens), `soak.json` (figures and invariants),
`soak.png` (step time and agents alive over wall time). Exit 0 only when every invariant held. With
`--heap-stats`, every process also writes malloc's own figures to OUT/heap_stats (`dcc_ros.heap_stats`), and
`soak.json` adds each process's growth of live memory, which the heap's swings do not blur as they blur RSS.
"""

from __future__ import annotations

import argparse
import bisect
import json
import os
import random
import re
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
BIN = Path(sys.executable).parent

from dcc_ros.heap_stats import HEAP_STATS_ENV, MALLOCS, malloc_env  # noqa: E402
from dcc_ros.swarm.plan import discovery_server_argv  # noqa: E402
from dcc_ros.transport import LOOPBACK_PROFILE, PROFILES_ENV, RANGE_ENV, SERVER_TRANSPORT_ENV  # noqa: E402

TAG_ENV = "DCC_SOAK_RUN"  # every process of the run inherits it: how leaks are found, whoever their parent
FAULT_CONTROL_ENV = "DCC_FAULT_CONTROL"
# Bounds (s) within which the swarm must step again after each kind of fault (from the fault's end: the SIGCONT,
# the restart, the burst's end), and within which a killed agent must be back. A restart of the simulator starts
# a fresh process and waits for every agent's match; a new launcher forks all agents again.
STEP_BOUND_S = {"agent_kill": 10.0, "agent_stop": 10.0, "loss": 10.0, "delay": 10.0, "discovery_kill": 10.0,
                "sim_restart": 60.0, "monitor_restart": 60.0, "launcher_kill": 120.0}
AGENT_BACK_S = 30.0
# After a SIGKILL of a launcher, all it started must be gone within this: each agent gets SIGTERM and ends its
# participant in order, which took 11-12 s for 32 agent processes at a load average of 40 on 2 cores.
LAUNCHER_GONE_S = 30.0
# Kinds applied a given number of times at even intervals (the offset: where in its share of the window), not in
# every round of the others.
SCHEDULED = {"discovery_kill": 0.3, "launcher_kill": 0.6}
KINDS = ["agent_kill", "agent_stop", "sim_restart", "monitor_restart", "discovery_kill", "launcher_kill", "loss",
         "delay"]
MOVES = {0: (-1, 0), 1: (1, 0), 2: (0, -1), 3: (0, 1), 4: (0, 0)}  # dcc_core's action order: up down left right stay


@dataclass
class Fault:
    kind: str
    t: float  # seconds since the soak started
    target: str
    pid: int | None = None
    detail: dict = field(default_factory=dict)
    end_t: float | None = None  # the fault's end (SIGCONT, restart, burst over); recovery counts from here
    recovered_s: float | None = None  # until the swarm stepped again
    agent_back_s: float | None = None  # kills: until the killed agent's new process matched its endpoints
    bound_s: float = 10.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _pdeathsig() -> None:
    import ctypes

    ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # die with the soak, even by SIGKILL
    os.setpgrp()


def _running(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.Error:
        return False


def tagged_processes(tag: str) -> list[psutil.Process]:
    """Every live process whose environment carries this run's tag (children of killed launchers included)."""
    found = []
    needle = f"{TAG_ENV}={tag}".encode()
    for pid in psutil.pids():
        if pid == os.getpid():
            continue
        try:
            with open(f"/proc/{pid}/environ", "rb") as fh:
                if needle in fh.read().split(b"\0"):
                    found.append(psutil.Process(pid))
        except (OSError, psutil.Error):
            continue
    return found


def domain_udp_inodes(domain: int, extra_ports: set[int]) -> dict[int, int]:
    """UDP socket inode -> port for sockets bound to this domain's RTPS ports (7400 + 250 d ... + 249)."""
    lo, hi = 7400 + 250 * domain, 7400 + 250 * domain + 249
    found = {}
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            port = int(parts[1].rsplit(":", 1)[1], 16)
            if lo <= port <= hi or port in extra_ports:
                found[int(parts[9])] = port
    return found


def socket_owners(inodes: dict[int, int]) -> list[dict]:
    owners = []
    for pid in psutil.pids():
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
                if link.startswith("socket:[") and int(link[8:-1]) in inodes:
                    owners.append({"pid": pid, "port": inodes[int(link[8:-1])],
                                   "name": psutil.Process(pid).name()})
        except (OSError, psutil.Error, ValueError):
            continue
    return owners


def mapped_shm(pid: int) -> set[str]:
    """The /dev/shm entries a process maps now."""
    try:
        maps = Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return set()
    return {line.split("/dev/shm/", 1)[1].strip() for line in maps.splitlines() if "/dev/shm/" in line}


def resident_mib(pid: int) -> tuple[float, float, float] | None:
    """(RSS, its anonymous part, its file-backed part) in MiB, from /proc/PID/status.

    The file-backed part is library and mapped-file pages the process has touched, shared with every other agent;
    a leak grows the anonymous part.
    """
    try:
        fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines())
        return tuple(int(fields[k].split()[0]) / 1024 for k in ("VmRSS", "RssAnon", "RssFile"))
    except (OSError, KeyError, ValueError):
        return None


def slopes(hours: np.ndarray, mib: np.ndarray) -> tuple[float, float]:
    """Linear-fit growth in MiB per hour over the whole series and over its second half (a growth that levels
    off, buffers filling up, shows a smaller late slope)."""
    whole = float(np.polyfit(hours, mib, 1)[0])
    half = len(hours) // 2
    return whole, (float(np.polyfit(hours[half:], mib[half:], 1)[0]) if len(hours) - half >= 3 else whole)


def after_warmup(points: list, warmup_s: float, min_span_s: float) -> np.ndarray | None:
    """The rows (time first) from `warmup_s` after a series' first one on, or None when fewer than 3 or spanning less
    than `min_span_s`: what both growth fits (RSS from /proc, malloc's in-use bytes) are read from."""
    if not points:
        return None
    pts = np.array([p for p in points if p[0] - points[0][0] >= warmup_s])
    return None if len(pts) < 3 or pts[-1, 0] - pts[0, 0] < min_span_s else pts


def heap_in_use_growth(folder: Path, warmup_s: float, min_span_s: float) -> dict:
    """Each process's growth of malloc's in-use bytes after `warmup_s` of its life, MiB per hour, from the files
    `dcc_ros.heap_stats` wrote to `folder` (a line cut short by a SIGKILL is skipped)."""
    series = []
    for path in sorted(folder.glob("*.jsonl")):
        rows = []
        for line in path.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        pts = after_warmup([(r["t"], r["in_use"] / 2**20, r["py_blocks"]) for r in rows], warmup_s, min_span_s)
        if pts is None:
            continue
        hours = pts[:, 0] / 3600.0
        whole, late = slopes(hours, pts[:, 1])
        series.append({"process": path.stem, "span_s": round(float(pts[-1, 0] - pts[0, 0]), 1),
                       "in_use_mib_first": round(float(pts[0, 1]), 2), "in_use_mib_last": round(float(pts[-1, 1]), 2),
                       "growth_mib_per_hour": round(whole, 2), "growth_second_half_mib_per_hour": round(late, 2),
                       "py_blocks_growth_per_hour": round(slopes(hours, pts[:, 2])[0])})
    series.sort(key=lambda s: -s["growth_mib_per_hour"])
    agents = [s["growth_mib_per_hour"] for s in series if s["process"].startswith("dcc_agent")]
    return {"processes": len(series), "max_mib_per_hour": series[0]["growth_mib_per_hour"] if series else None,
            "agents_median_mib_per_hour": float(np.median(agents)) if agents else None, "series": series[:10]}


def shm_entries() -> dict[str, float]:
    """Fast DDS's shared-memory segments, ports and locks in /dev/shm, with their change times."""
    out = {}
    for entry in Path("/dev/shm").iterdir():
        if entry.name.startswith(("fastrtps_", "fast_datasharing", "sem.fastrtps_", "fastdds_")):
            try:
                out[entry.name] = entry.stat().st_ctime
            except OSError:
                pass
    return out


class TraceTail:
    """Follows the simulator's trace of every segment: when each line arrived (wall time), for recovery and plots."""

    def __init__(self) -> None:
        self.arrivals: list[tuple[float, int, int]] = []  # (t, segment, step)
        self.lock = threading.Lock()
        self._files: dict[int, tuple[Path, int]] = {}

    def follow(self, segment: int, path: Path) -> None:
        with self.lock:
            self._files[segment] = (path, 0)

    def poll(self, now: float) -> None:
        with self.lock:
            for seg, (path, offset) in list(self._files.items()):
                try:
                    with path.open("rb") as fh:
                        fh.seek(offset)
                        data = fh.read()
                except OSError:
                    continue
                end = data.rfind(b"\n")
                if end < 0:
                    continue
                for line in data[:end].splitlines():
                    if line.strip():
                        self.arrivals.append((now, seg, int(json.loads(line)["step"])))
                self._files[seg] = (path, offset + end + 1)

    def first_after(self, t: float) -> float | None:
        with self.lock:
            for arrival, _, _ in self.arrivals:
                if arrival > t:
                    return arrival
        return None

    def count(self) -> int:
        with self.lock:
            return len(self.arrivals)


class Soak:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.out = Path(args.out).resolve()
        self.rng = random.Random(args.seed)
        self.tag = secrets.token_hex(8)
        self.t0 = time.monotonic()
        self.tail = TraceTail()
        self.faults: list[Fault] = []
        self.events: list[dict] = []  # unplanned: a launcher that exited by itself
        self.alive_samples: list[tuple[float, int, int]] = []  # (t, alive agent processes, stopped ones)
        self.rss: dict[int, list[tuple[float, float, float, float]]] = {}  # pid -> [(t, RSS, anon, file MiB)]
        self.rss_name: dict[int, str] = {}
        self.ds: list[subprocess.Popen | None] = [None, None]
        self.ds_ports = [free_udp_port(), free_udp_port()]
        self.sim_launcher: subprocess.Popen | None = None
        self.agent_launcher: subprocess.Popen | None = None
        self.segment = -1
        self.generation = -1
        self.leaks_mid_run: list[dict] = []
        self.shm_before = shm_entries()
        self.shm_seen: set[str] = set()  # /dev/shm entries this run's processes were seen mapping
        self.fault_log = None
        self.stop_sampling = threading.Event()
        self.control = self.out / "fault_control.json"

    # --- time and logging -------------------------------------------------------------------------------
    def now(self) -> float:
        return time.monotonic() - self.t0

    def log(self, fault: Fault) -> None:
        self.fault_log.write(json.dumps({k: v for k, v in asdict(fault).items()
                                         if k not in ("recovered_s", "agent_back_s")}) + "\n")
        self.fault_log.flush()

    # --- the environment and the processes ---------------------------------------------------------------
    def env(self) -> dict[str, str]:
        env = dict(os.environ)
        env.update({
            "ROS_DOMAIN_ID": str(self.args.domain), "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
            PROFILES_ENV: str(LOOPBACK_PROFILE), RANGE_ENV: "SUBNET", "PYTHONUNBUFFERED": "1",
            "ROS_LOG_DIR": str(self.out / "ros_log"), TAG_ENV: self.tag, FAULT_CONTROL_ENV: str(self.control),
            "DCC_SWARM_KEY": self.key,
        })
        if self.args.heap_stats:
            env[HEAP_STATS_ENV] = str(self.out / "heap_stats")
        env.pop("ROS_DISCOVERY_SERVER", None)
        return malloc_env(env, self.args.malloc)  # the discovery servers too, as dcc-swarm's own

    def start_ds(self, k: int) -> None:
        argv = discovery_server_argv(k, "127.0.0.1", self.ds_ports[k], str(LOOPBACK_PROFILE))
        log = open(self.out / "logs" / f"discovery_server_{k}.log", "a")  # noqa: SIM115
        self.ds[k] = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT,
                                      env={**self.env(), **SERVER_TRANSPORT_ENV}, preexec_fn=_pdeathsig)
        log.close()

    def servers(self) -> str:
        # Fast DDS: the i-th entry of the list is the server with id i.
        return ";".join(f"127.0.0.1:{p}" for p in self.ds_ports)

    def swarm_argv(self, out: Path) -> list[str]:
        a = self.args
        argv = [str(BIN / "dcc-swarm"), "--policy", str(a.policy), "--test-set", str(self.test_set), "--case", "0",
                "--episodes", "1000000", "--max-steps", str(a.max_steps), "--step-deadline", str(a.step_deadline),
                "--wait-timeout", str(a.wait_timeout), "--lost-after", str(a.lost_after),
                "--discovery-server", self.servers(), "--quiet", "--out", str(out),
                "--agents-per-process", "1", "--malloc", a.malloc]
        if a.shield != "none":
            argv += ["--shield", a.shield]
        return argv

    def start_sim(self) -> None:
        self.segment += 1
        out = self.out / "sim" / f"seg_{self.segment}"
        out.mkdir(parents=True, exist_ok=True)
        log = open(out.parent / f"seg_{self.segment}.log", "w")  # noqa: SIM115
        self.sim_launcher = subprocess.Popen([*self.swarm_argv(out), "--agents-here", "none"], stdout=log,
                                             stderr=subprocess.STDOUT, env=self.env(), preexec_fn=_pdeathsig)
        log.close()
        self.tail.follow(self.segment, out / "trace.jsonl")

    def start_agents(self) -> None:
        self.generation += 1
        out = self.out / "agents" / f"gen_{self.generation}"
        out.mkdir(parents=True, exist_ok=True)
        log = open(out.parent / f"gen_{self.generation}.log", "w")  # noqa: SIM115
        self.agent_launcher = subprocess.Popen([*self.swarm_argv(out), "--agents-here", "all", "--no-sim",
                                                "--respawn"], stdout=log, stderr=subprocess.STDOUT, env=self.env(),
                                               preexec_fn=_pdeathsig)
        log.close()

    def agent_logs(self) -> Path:
        return self.out / "agents" / f"gen_{self.generation}" / "logs"

    def launcher_children(self, launcher: subprocess.Popen | None) -> list[psutil.Process]:
        if launcher is None:
            return []
        try:
            return psutil.Process(launcher.pid).children(recursive=True)
        except psutil.Error:
            return []

    def agent_procs(self) -> dict[int, psutil.Process]:
        """Agent id -> its live process (forked agents carry their id in their name)."""
        procs = {}
        for p in self.launcher_children(self.agent_launcher):
            try:
                m = re.fullmatch(r"dcc_agent_(\d+)", p.name())
            except psutil.Error:
                continue
            if m:
                procs[int(m.group(1))] = p
        return procs

    def named_child(self, name: str) -> psutil.Process | None:
        for p in self.launcher_children(self.sim_launcher):
            try:
                if any(f"dcc_ros.{name}" == part for part in p.cmdline()):
                    return p
            except psutil.Error:
                continue
        return None

    def matched_count(self, agent: int) -> int:
        try:
            return (self.agent_logs() / f"dcc_agent_{agent}.log").read_text(errors="replace").count(
                "endpoints matched")
        except OSError:
            return 0

    # --- sampling ------------------------------------------------------------------------------------------
    def sampler(self) -> None:
        last_rss = -1e9
        while not self.stop_sampling.is_set():
            t = self.now()
            self.tail.poll(t)
            procs = self.agent_procs()
            stopped = 0
            for p in procs.values():
                try:
                    stopped += p.status() == psutil.STATUS_STOPPED
                except psutil.Error:
                    pass
            self.alive_samples.append((t, len(procs), stopped))
            if t - last_rss >= self.args.rss_every:
                last_rss = t
                for agent, p in procs.items():
                    if (mib := resident_mib(p.pid)) is None:
                        continue
                    self.rss.setdefault(p.pid, []).append((t, *mib))
                    self.rss_name[p.pid] = f"dcc_agent_{agent}"
                    self.shm_seen |= mapped_shm(p.pid)
                for server in self.ds:  # a SIGKILLed server's segment would outlive it too
                    if server is not None and server.poll() is None:
                        self.shm_seen |= mapped_shm(server.pid)
            time.sleep(0.2)

    # --- supervision: restart what a fault (or anything else) ended -----------------------------------------
    def supervise(self) -> None:
        if self.sim_launcher is not None and self.sim_launcher.poll() is not None:
            self.restart_sim_side()
        if self.agent_launcher is not None and self.agent_launcher.poll() is not None:
            self.events.append({"t": round(self.now(), 2), "event": "agent launcher exited",
                                "code": self.agent_launcher.returncode})
            self.start_agents()
        for k in (0, 1):
            if self.ds[k] is not None and self.ds[k].poll() is not None and not self.ds_down(k):
                self.events.append({"t": round(self.now(), 2), "event": f"discovery server {k} exited"})
                self.start_ds(k)

    def ds_down(self, k: int) -> bool:
        return getattr(self, f"_ds_down_{k}", False)

    def restart_sim_side(self) -> None:
        self.sim_launcher.wait()
        self.start_sim()
        for f in self.faults:
            if f.kind in ("sim_restart", "monitor_restart") and f.end_t is None:
                f.end_t = self.now()

    def sleep(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.supervise()
            time.sleep(0.1)

    def wait_for_steps(self, count: int, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.supervise()
            if self.tail.count() >= count:
                return True
            time.sleep(0.2)
        return False

    # --- faults ----------------------------------------------------------------------------------------------
    def set_control(self, drop_rate: float, delay_s: float) -> None:
        tmp = self.control.with_suffix(".tmp")
        tmp.write_text(json.dumps({"drop_rate": drop_rate, "delay_s": delay_s}))
        tmp.replace(self.control)  # agents read it whole or not at all

    def kill_agent(self, note: str = "") -> Fault | None:
        deadline = time.monotonic() + AGENT_BACK_S
        while not (procs := self.agent_procs()) and time.monotonic() < deadline:
            self.sleep(0.5)  # a launcher just started: its agents are still being forked
        if not procs:
            return None
        agent = self.rng.choice(sorted(procs))
        before = self.matched_count(agent)
        fault = Fault("agent_kill", round(self.now(), 2), f"dcc_agent_{agent}", procs[agent].pid,
                      {"agent": agent, "matched_before": before, "generation": self.generation, **(
                          {"note": note} if note else {})}, bound_s=STEP_BOUND_S["agent_kill"])
        try:
            procs[agent].send_signal(signal.SIGKILL)
        except psutil.Error:
            return None
        fault.end_t = self.now()
        self.faults.append(fault)
        self.log(fault)
        return fault

    def apply(self, kind: str) -> None:
        t = round(self.now(), 2)
        bound = STEP_BOUND_S[kind]
        if kind == "agent_kill":
            self.kill_agent()
        elif kind == "agent_stop":
            procs = self.agent_procs()
            if not procs:
                return
            agent = self.rng.choice(sorted(procs))
            stall = round(self.rng.uniform(2.0, 6.0), 1)
            fault = Fault(kind, t, f"dcc_agent_{agent}", procs[agent].pid, {"stall_s": stall}, bound_s=bound)
            self.faults.append(fault)
            self.log(fault)
            procs[agent].send_signal(signal.SIGSTOP)
            self.sleep(stall)
            try:
                procs[agent].send_signal(signal.SIGCONT)
            except psutil.Error:
                pass
            fault.end_t = self.now()
        elif kind in ("sim_restart", "monitor_restart"):
            proc = self.named_child("sim_node" if kind == "sim_restart" else "monitor_node")
            if proc is None:
                return
            fault = Fault(kind, t, "dcc_sim" if kind == "sim_restart" else "dcc_monitor", proc.pid,
                          {"segment": self.segment}, bound_s=bound)
            self.faults.append(fault)
            self.log(fault)
            proc.send_signal(signal.SIGKILL)  # its launcher stops the rest; supervise() starts a fresh one
        elif kind == "discovery_kill":
            k = self.ds_kills % 2  # alternate, so each server in turn is the one left
            self.ds_kills += 1
            proc = self.ds[k]
            fault = Fault(kind, t, f"discovery_server_{k}", proc.pid, {"down_s": 0.0}, bound_s=bound)
            self.faults.append(fault)
            self.log(fault)
            setattr(self, f"_ds_down_{k}", True)
            proc.kill()
            proc.wait()
            fault.end_t = self.now()  # the swarm must go on stepping with the server gone
            self.sleep(2.0)
            # The point of redundancy: an agent that restarts while this server is gone must rejoin.
            self.kill_agent(note=f"while discovery_server_{k} is down")
            self.sleep(self.rng.uniform(6.0, 12.0))
            self.start_ds(k)
            setattr(self, f"_ds_down_{k}", False)
            fault.detail["down_s"] = round(self.now() - fault.t, 2)
            fault.detail["restarted_pid"] = self.ds[k].pid
        elif kind == "launcher_kill":
            launcher = self.agent_launcher
            fault = Fault(kind, t, f"agent launcher gen_{self.generation}", launcher.pid,
                          {"generation": self.generation}, bound_s=bound)
            self.faults.append(fault)
            self.log(fault)
            before = {p.pid for p in self.launcher_children(launcher)}
            launcher.send_signal(signal.SIGKILL)
            launcher.wait()
            deadline = time.monotonic() + LAUNCHER_GONE_S
            left = before
            while time.monotonic() < deadline and left:
                left = {pid for pid in left if _running(pid)}
                time.sleep(0.2)
            fault.detail["left_after_kill"] = sorted(left)
            if left:
                self.leaks_mid_run.append({"after": "launcher SIGKILL", "pids": sorted(left)})
            fault.detail["gone_s"] = round(self.now() - t, 2) if not left else None
            self.start_agents()  # a second launcher on the same machine must start cleanly
            fault.end_t = self.now()
            # Back when every agent of the new launcher has matched its endpoints.
            deadline = time.monotonic() + bound
            while time.monotonic() < deadline and not all(self.matched_count(i) for i in range(self.args.agents)):
                self.sleep(0.5)
            if all(self.matched_count(i) for i in range(self.args.agents)):
                fault.agent_back_s = round(self.now() - fault.t, 2)
        elif kind in ("loss", "delay"):
            rate = round(self.rng.uniform(0.02, 0.2), 3) if kind == "loss" else 0.0
            delay = round(self.rng.uniform(0.02, 0.15), 3) if kind == "delay" else 0.0
            burst = round(self.rng.uniform(5.0, 15.0), 1)
            fault = Fault(kind, t, "every agent", None, {"drop_rate": rate, "delay_s": delay, "burst_s": burst},
                          bound_s=bound)
            self.faults.append(fault)
            self.log(fault)
            self.set_control(rate, delay)
            self.sleep(burst)
            self.set_control(0.0, 0.0)
            fault.end_t = self.now()

    def next_kind(self, kinds: list[str]) -> str | None:
        """The next fault: every other kind in turn (shuffled per round); the discovery-server and launcher kills
        at even intervals of the run's fault window (the first after a round's first few faults, so short runs
        get one). A launcher kill restarts every agent process: scheduled, so agents live long enough between two
        of them for their memory growth to be measured."""
        for kind, due in self.due.items():
            if due and self.now() >= due[0]:
                due.pop(0)
                return kind
        if not kinds:
            others = [k for k in self.args.kinds if k not in SCHEDULED]
            self.rng.shuffle(others)
            kinds += others
        return kinds.pop(0) if kinds else None

    def recovered_from_last(self) -> None:
        """Before the next fault: the swarm steps again after the last one (within its bound), so each fault's
        recovery is its own."""
        if not self.faults:
            return
        last = self.faults[-1]
        deadline = time.monotonic() + last.bound_s
        # A restart's end is when its fresh launcher started (supervise() sets it): until then, no line counts.
        while time.monotonic() < deadline and (last.end_t is None or self.tail.first_after(last.end_t) is None):
            self.sleep(0.2)

    # --- the run -----------------------------------------------------------------------------------------------
    def run(self) -> int:
        a = self.args
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "logs").mkdir(exist_ok=True)
        self.key = secrets.token_hex(16)  # one swarm key for every launcher; never written to disk
        self.ds_kills = 0
        self.set_control(0.0, 0.0)
        self.test_set = self.make_instance()
        self.fault_log = (self.out / "faults.jsonl").open("w")
        for k in (0, 1):
            self.start_ds(k)
        self.start_sim()
        self.start_agents()
        sampler = threading.Thread(target=self.sampler, daemon=True)
        sampler.start()
        end = self.t0 + a.minutes * 60
        started = self.wait_for_steps(5, timeout=a.start_timeout)
        window = (self.now(), a.minutes * 60 - a.settle)
        span = max(0.0, window[1] - window[0])
        counts = {"discovery_kill": a.discovery_kills, "launcher_kill": a.launcher_kills}
        self.due = {kind: [window[0] + span * (i + offset) / counts[kind] for i in range(counts[kind])]
                    if started and kind in a.kinds else [] for kind, offset in SCHEDULED.items()}
        print(f"soak: {a.agents} agents, {a.minutes} min; first steps after {self.now():.0f} s" if started
              else "soak: the swarm never started", flush=True)
        kinds: list[str] = []
        while started:
            gap = self.rng.uniform(*a.fault_every)
            if time.monotonic() + gap > end - a.settle:
                break
            self.sleep(gap)
            self.recovered_from_last()
            kind = self.next_kind(kinds)
            pending = [due[0] for due in self.due.values() if due]
            if kind is None and pending:  # only scheduled kinds asked: wait for the next one
                self.sleep(max(0.0, min(pending) - self.now()))
                continue
            if kind is None:
                break
            print(f"soak: t={self.now():.0f}s {kind}", flush=True)
            self.apply(kind)
        while time.monotonic() < end:
            self.sleep(min(1.0, end - time.monotonic()))
        self.sleep(0.0)
        self.measure_recovery(final=True)
        self.teardown()
        self.stop_sampling.set()
        sampler.join(timeout=5)
        self.tail.poll(self.now())
        report = self.report(started)
        (self.out / "soak.json").write_text(json.dumps(report, indent=2))
        self.plot()
        self.fault_log.close()
        print(f"soak: {'all invariants held' if report['ok'] else 'FAILED: ' + '; '.join(report['violations'])}"
              f" -> {self.out / 'soak.json'}", flush=True)
        return 0 if report["ok"] else 1

    def make_instance(self) -> Path:
        from dcc_core.data.instances import random_instance
        from dcc_core.data.testsets import save

        a = self.args
        side = a.map_size or max(12, int(round((a.agents / 0.1) ** 0.5)))  # about 10 % of the cells hold an agent
        path = self.out / f"{side}length_{a.agents}agents_0.2density_seed{a.seed}.pth"
        save(path, [random_instance(np.random.default_rng(a.seed), side, a.agents, 0.2)])
        return path

    def measure_recovery(self, final: bool = False) -> None:
        for f in self.faults:
            start = f.end_t if f.end_t is not None else f.t
            first = self.tail.first_after(start)
            f.recovered_s = None if first is None else round(first - start, 2)
            if f.kind == "agent_kill":
                f.agent_back_s = self.agent_back(f)

    def agent_back(self, f: Fault) -> float | None:
        """When the killed agent's new process matched its endpoints again (its log's time stamp)."""
        log = self.out / "agents" / f"gen_{f.detail['generation']}" / "logs" / f"{f.target}.log"
        try:
            lines = [ln for ln in log.read_text(errors="replace").splitlines() if "endpoints matched" in ln]
        except OSError:
            return None
        if len(lines) <= f.detail["matched_before"]:
            return None
        m = re.search(r"\[(\d+\.\d+)\]", lines[f.detail["matched_before"]])
        if not m:
            return None
        wall_at_kill = self.wall0 + f.t
        return round(float(m.group(1)) - wall_at_kill, 2)

    def teardown(self) -> None:
        # The simulator's launcher by SIGINT (its records are written), then the agents' launcher and the servers by
        # SIGKILL: nothing of the run may outlive its launchers, however they end.
        if self.sim_launcher is not None and self.sim_launcher.poll() is None:
            self.sim_launcher.send_signal(signal.SIGINT)
            try:
                self.sim_launcher.wait(timeout=120)
            except subprocess.TimeoutExpired:
                self.sim_launcher.kill()
                self.sim_launcher.wait()
        if self.agent_launcher is not None and self.agent_launcher.poll() is None:
            self.agent_launcher.kill()
            self.agent_launcher.wait()
        for k in (0, 1):
            if self.ds[k] is not None and self.ds[k].poll() is None:
                self.ds[k].kill()
                self.ds[k].wait()
        deadline = time.monotonic() + LAUNCHER_GONE_S
        while time.monotonic() < deadline and tagged_processes(self.tag):
            time.sleep(0.2)

    # --- the report ---------------------------------------------------------------------------------------------
    def segments(self) -> list[tuple[int, list[dict], list[int], dict[int, int]]]:
        """Per segment: the trace lines, the episode ids in order (the simulator's log), the steps of each ended
        episode (its records)."""
        out = []
        for k in range(self.segment + 1):
            d = self.out / "sim" / f"seg_{k}"
            trace = []
            if (d / "trace.jsonl").exists():
                trace = [json.loads(ln) for ln in (d / "trace.jsonl").read_text().splitlines() if ln.strip()]
            log = d / "logs" / "sim.log"
            ids = [int(m) for m in re.findall(r"episode (\d+) starts", log.read_text(errors="replace"))] \
                if log.exists() else []
            steps: dict[int, int] = {}
            if (d / "sim_results.jsonl").exists():
                for ln in (d / "sim_results.jsonl").read_text().splitlines():
                    rec = json.loads(ln) if ln.strip() else {}
                    if "episode_id" in rec:
                        steps[int(rec["episode_id"])] = (int(rec["steps"]), int(rec.get("conflicts", 0)),
                                                         int(rec.get("missing_actions", 0)))
            out.append((k, trace, ids, steps))
        return out

    def killed_mid_step(self) -> dict[tuple[int, int], set[int]]:
        """(segment, trace line index) -> the agents SIGKILLed while that step was in progress: the killed process's
        requests for it went out, and its respawned process decided the step again from a fresh hidden state (other
        requests). The lines seen from the kill until the new process was back, and two more: a line is seen up to
        one sampling period after it is written, and a busy swarm of 64 steps on while the agent is away."""
        seen_in: dict[int, int] = {}
        lines = []  # (segment, index of the line in its segment), in order of arrival
        for _, seg, _ in self.tail.arrivals:
            lines.append((seg, seen_in.get(seg, 0)))
            seen_in[seg] = seen_in.get(seg, 0) + 1
        times = [t for t, _, _ in self.tail.arrivals]
        killed: dict[tuple[int, int], set[int]] = {}
        for f in self.faults:
            if f.kind == "agent_kill":
                first = bisect.bisect_right(times, f.t)
                back = bisect.bisect_right(times, f.t + (f.agent_back_s or 0.0))
                for line in lines[first:back + 2]:
                    killed.setdefault(line, set()).add(int(f.detail["agent"]))
        return killed

    def check_trace(self) -> dict:
        lines = dups = lost = conflicts = audited = executed = 0
        monitor_steps = monitor_mismatch = monitor_extra = monitor_redone = 0
        mismatches: list[dict] = []
        killed = self.killed_mid_step()
        for k, trace, ids, records in self.segments():
            lines += len(trace)
            line_index = {id(rec): i for i, rec in enumerate(trace)}
            # Split the trace into episodes: steps run 0, 1, 2, ... and start again at 0 with the next episode.
            episodes: list[list[dict]] = []
            for rec in trace:
                if not episodes or rec["step"] == 0 and episodes[-1][-1]["step"] != 0 or \
                        rec["step"] < episodes[-1][-1]["step"]:
                    episodes.append([rec])
                else:
                    episodes[-1].append(rec)
            by_id: dict[int, dict[int, dict]] = {}  # episode -> step -> its (first) trace line
            for i, ep in enumerate(episodes):
                steps = [r["step"] for r in ep]
                dups += len(steps) - len(set(steps))
                lost += (max(steps) + 1) - len(set(steps))  # a gap in the steps: a step without its line
                ep_id = ids[i] if i < len(ids) else None
                if ep_id is not None:
                    by_step = by_id[ep_id] = {}
                    for rec in ep:
                        by_step.setdefault(rec["step"], rec)
                    if ep_id in records:  # an ended episode: its record counts its executed steps
                        executed += records[ep_id][0]
                        audited += records[ep_id][1]
                        lost += max(0, records[ep_id][0] - len(set(steps)))
                        dups += max(0, len(ep) - records[ep_id][0])
                    else:
                        executed += len(set(steps))
                conflicts += moves_conflicts(ep)
            m_file = self.out / "sim" / f"seg_{k}" / "comm_steps.jsonl"
            closed = set()
            summary = self.out / "sim" / f"seg_{k}" / "monitor_summary.json"
            if summary.exists():
                closed = set(json.loads(summary.read_text()).get("closed_episodes", []))
            counted: dict[tuple[int, int], list[tuple[int, int]]] = {}
            if m_file.exists():
                for ln in m_file.read_text().splitlines():
                    if ln.strip():
                        c = json.loads(ln)
                        key = (int(c["episode"]), int(c["step"]))
                        counted.setdefault(key, []).extend(tuple(p) for p in c["pairs"])
            for (ep_id, step), pairs in counted.items():
                by_step = by_id.get(ep_id)
                if by_step is None:
                    continue
                last = max(by_step)
                # Steps it saw in full: every step of an episode it closed (drained), else those it flushed as
                # the episode went on (3 steps behind the status); a monitor killed mid-episode loses the rest.
                if ep_id not in closed and step > last - 4:
                    continue
                line = by_step.get(step)
                if line is None:
                    continue
                monitor_steps += 1
                traced = sorted(tuple(p) for p in line["requests"])
                seen = sorted(pairs)
                # A step an agent was killed in: its requests are two processes' (the monitor saw the first's), the
                # trace's the second's; every other agent's must still match.
                redone = killed.get((k, line_index[id(line)]))
                differed = traced != seen
                if redone and differed:
                    traced, seen = ([p for p in x if p[0] not in redone] for x in (traced, seen))
                # Every request the trace holds, the monitor counted. It counts more only in an episode where some
                # action missed its deadline (a stalled, killed or restarting agent's requests went out, its action
                # was not applied): there the trace's requests must be a subset, elsewhere equal.
                missed = records.get(ep_id, (0, 0, 1))[2] > 0
                if not set(traced) <= set(seen) or (not missed and traced != seen):
                    monitor_mismatch += 1
                    if len(mismatches) < 20:
                        mismatches.append({"segment": k, "episode": ep_id, "step": step, "trace": traced,
                                           "monitor": seen})
                elif traced != seen:
                    monitor_extra += 1
                elif differed:  # leaving the killed agents' own requests out reconciled the step
                    monitor_redone += 1
        return {"trace_lines": lines, "steps": executed, "duplicate_trace_lines": dups, "lost_trace_lines": lost,
                "conflicts": conflicts, "audited_conflicts": audited, "monitor_steps_compared": monitor_steps,
                "monitor_mismatches": monitor_mismatch, "monitor_mismatch_examples": mismatches,
                "monitor_extra_requests_steps": monitor_extra, "monitor_steps_redone_by_respawn": monitor_redone}

    def rss_growth(self) -> tuple[float, list[dict]]:
        series = []
        for pid, samples in self.rss.items():
            pts = after_warmup(samples, self.args.rss_warmup, self.args.rss_min_span)
            if pts is None:
                continue
            hours = pts[:, 0] / 3600.0
            (rss, rss_late), (anon, anon_late), (file, _) = (slopes(hours, pts[:, i]) for i in (1, 2, 3))
            every = max(1, len(pts) // 60)  # the series itself, about 60 points, for a look at its shape
            series.append({"process": self.rss_name[pid], "pid": pid, "span_s": round(pts[-1, 0] - pts[0, 0], 1),
                           "rss_mib_first": round(pts[0, 1], 1), "rss_mib_last": round(pts[-1, 1], 1),
                           "growth_mib_per_hour": round(rss, 2), "growth_second_half_mib_per_hour": round(rss_late, 2),
                           "anon_growth_mib_per_hour": round(anon, 2),
                           "anon_growth_second_half_mib_per_hour": round(anon_late, 2),
                           "file_growth_mib_per_hour": round(file, 2),
                           "samples_t_rss_anon_file": [[round(float(x), 2) for x in row] for row in pts[::every]]})
        series.sort(key=lambda s: -s["growth_mib_per_hour"])
        return (series[0]["growth_mib_per_hour"] if series else 0.0), series

    def report(self, started: bool) -> dict:
        self.measure_recovery()
        trace = self.check_trace()
        left = tagged_processes(self.tag)
        inodes = domain_udp_inodes(self.args.domain, set(self.ds_ports))
        sockets = [o for o in socket_owners(inodes) if o["pid"] in {p.pid for p in left}]
        # Ours: a Fast DDS port segment of this domain's ports, or a segment one of this run's processes mapped (the
        # machine's other ROS programs make their own in other domains).
        lo, hi = 7400 + 250 * self.args.domain, 7400 + 250 * self.args.domain + 249
        new_shm = [name for name, ctime in shm_entries().items()
                   if name not in self.shm_before and ctime >= self.wall0 - 1 and (
                       name in self.shm_seen or ((m := re.search(r"port(\d+)", name)) and lo <= int(m.group(1)) <= hi))]
        leaked = ([{"kind": "process", "pid": p.pid, "name": p.name()} for p in left if p.is_running()]
                  + [{"kind": "participant_socket", **s} for s in sockets]
                  + [{"kind": "dev_shm", "name": name} for name in new_shm]
                  + [{"kind": "process_after_launcher_kill", **x} for x in self.leaks_mid_run])
        growth, series = self.rss_growth()
        with open(self.out / "rss_samples.json", "w") as f:  # every sample, for a closer look than soak.json's
            json.dump({str(pid): {"process": self.rss_name[pid], "t_rss_anon_file_mib": [
                [round(x, 2) for x in row] for row in rows]} for pid, rows in self.rss.items()}, f)
        unrecovered = []
        for f in self.faults:
            if f.recovered_s is None or f.recovered_s > f.bound_s:
                unrecovered.append({"kind": f.kind, "t": f.t, "target": f.target, "why": "no step within bound",
                                    "recovered_s": f.recovered_s, "bound_s": f.bound_s})
            elif f.kind in ("agent_kill", "launcher_kill") and (
                    f.agent_back_s is None or f.agent_back_s > (AGENT_BACK_S if f.kind == "agent_kill" else f.bound_s)):
                unrecovered.append({"kind": f.kind, "t": f.t, "target": f.target, "why": "agent not back in bound",
                                    "agent_back_s": f.agent_back_s, "bound_s": AGENT_BACK_S})
        violations = []
        if not started:
            violations.append("the swarm never started")
        for name in ("duplicate_trace_lines", "lost_trace_lines", "conflicts", "audited_conflicts",
                     "monitor_mismatches"):
            if trace[name]:
                violations.append(f"{name}: {trace[name]}")
        if trace["steps"] != trace["trace_lines"]:
            violations.append(f"executed steps {trace['steps']} != trace lines {trace['trace_lines']}")
        if unrecovered:
            violations.append(f"{len(unrecovered)} faults not recovered within their bound")
        if leaked:
            violations.append(f"leaked: {leaked[:5]}")
        rss_evaluated = bool(series)
        if rss_evaluated and growth >= self.args.rss_limit:
            violations.append(f"RSS growth {growth:.1f} MiB/h >= {self.args.rss_limit}")
        kinds_run = sorted({f.kind for f in self.faults})
        steps_wall = self.step_times()
        return {
            "ok": not violations, "violations": violations,
            "agents": self.args.agents, "minutes": self.args.minutes, "seed": self.args.seed,
            "shield": self.args.shield, "malloc": self.args.malloc, "wall_s": round(self.now(), 1), **trace,
            "step_time_s": {"median": float(np.median(steps_wall)) if steps_wall else None,
                            "p95": float(np.percentile(steps_wall, 95)) if steps_wall else None,
                            "max": float(max(steps_wall)) if steps_wall else None},
            "segments": self.segment + 1, "agent_launchers": self.generation + 1,
            "faults": [{"kind": f.kind, "t": f.t, "target": f.target, "pid": f.pid,
                        "recovered_s": f.recovered_s, "bound_s": f.bound_s,
                        **({"agent_back_s": f.agent_back_s} if f.agent_back_s is not None else {}), **f.detail}
                       for f in self.faults],
            "fault_kinds": {k: sum(f.kind == k for f in self.faults) for k in kinds_run},
            "unrecovered_faults": unrecovered, "events": self.events, "leaked": leaked,
            "rss_growth_mib_per_hour": growth, "rss_evaluated": rss_evaluated,
            "rss_warmup_s": self.args.rss_warmup, "rss_series_min_span_s": self.args.rss_min_span,
            "rss_series": series[:10],
            **({"heap_in_use_growth": heap_in_use_growth(self.out / "heap_stats", self.args.rss_warmup,
                                                         self.args.rss_min_span)} if self.args.heap_stats else {}),
            "bounds_s": {"step_after": STEP_BOUND_S, "agent_back": AGENT_BACK_S, "launcher_gone": LAUNCHER_GONE_S},
        }

    def step_times(self) -> list[float]:
        times = []
        arrivals = self.tail.arrivals
        for (t0, s0, _), (t1, s1, _) in zip(arrivals, arrivals[1:], strict=False):
            if s0 == s1 and t1 > t0:
                times.append(t1 - t0)
        return times

    def plot(self) -> None:
        plt = pyplot()
        fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(11, 8.5), sharex=True)
        arr = self.tail.arrivals
        xs, ys = [], []
        for (t0, s0, _), (t1, s1, _) in zip(arr, arr[1:], strict=False):
            if s0 == s1:
                xs.append(t1 / 60)
                ys.append(t1 - t0)
        ax1.plot(xs, ys, ".", ms=2)
        ax1.set_ylabel("step time (s, wall)")
        ax1.set_yscale("log")
        ax2.step([t / 60 for t, _, _ in self.alive_samples], [n - s for _, n, s in self.alive_samples], where="post",
                 label="agents alive and running")
        ax2.set_ylabel("agents")
        memory_panel(ax3, self.rss, self.args.rss_warmup)
        ax3.set_xlabel("wall time (min)")
        colors = dict(zip(KINDS, plt.rcParams["axes.prop_cycle"].by_key()["color"], strict=False))
        for f in self.faults:
            for ax in (ax1, ax2, ax3):
                ax.axvline(f.t / 60, color=colors.get(f.kind, "k"), lw=0.6, alpha=0.6)
        handles = [plt.Line2D([], [], color=c, label=k) for k, c in colors.items()]
        ax2.legend(handles=handles, fontsize=7, ncol=4, loc="lower left")
        ax1.set_title(f"soak: {self.args.agents} agents, {self.args.minutes} min, seed {self.args.seed}")
        fig.tight_layout()
        fig.savefig(self.out / "soak.png", dpi=110)
        plt.close(fig)


def pyplot():  # noqa: ANN201 - matplotlib.pyplot, imported only when a figure is drawn
    """matplotlib's pyplot on the file-only Agg backend (a soak runs without a display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def memory_panel(ax: object, rss: dict[int, list[tuple[float, ...]]], warmup_s: float) -> None:
    """Each agent process's anonymous RSS (a running median of 7 samples: the heap trims make a sawtooth), relative to
    its value when its warm-up ended (grey: the warm-up)."""
    for rows in rss.values():
        if len(rows) < 7:
            continue
        t = np.array([r[0] for r in rows])
        anon = np.median(np.lib.stride_tricks.sliding_window_view(np.array([r[2] for r in rows]), 7), axis=1)
        t = t[3:-3]
        late = t - rows[0][0] >= warmup_s
        if not late.any():
            continue
        base = anon[late][0]
        ax.plot(t[~late] / 60, anon[~late] - base, color="0.75", lw=0.6)
        ax.plot(t[late] / 60, anon[late] - base, lw=0.8)
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_ylabel(f"anonymous RSS (MiB)\nvs. at {warmup_s / 60:.0f} min of life")


def memory_figure(run_dir: Path, warmup_s: float) -> int:
    """The memory panel of an earlier run on its own: RUN_DIR/soak_memory.png from RUN_DIR/rss_samples.json."""
    plt = pyplot()
    samples_file = run_dir / "rss_samples.json"
    try:
        samples = json.loads(samples_file.read_text())
        rss = {int(pid): [tuple(row) for row in s["t_rss_anon_file_mib"]] for pid, s in samples.items()}
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"soak: cannot read RSS samples from {samples_file}: {e}", file=sys.stderr)
        return 2
    fig, ax = plt.subplots(figsize=(11, 4))
    memory_panel(ax, rss, warmup_s)
    ax.set_xlabel("wall time (min)")
    fig.tight_layout()
    fig.savefig(run_dir / "soak_memory.png", dpi=110)
    plt.close(fig)
    print(f"soak: wrote {run_dir / 'soak_memory.png'}")
    return 0


def moves_conflicts(ep: list[dict]) -> int:
    """Vertex and swap conflicts of the executed moves: positions before step t and before step t + 1."""
    count = 0
    for a, b in zip(ep, ep[1:], strict=False):
        if b["step"] != a["step"] + 1:
            continue
        before = [tuple(p) for p in a["positions"]]
        after = [tuple(p) for p in b["positions"]]
        count += len(after) - len(set(after))
        where = {p: i for i, p in enumerate(before)}
        for i, p in enumerate(after):
            j = where.get(p)
            if j is not None and j != i and after[j] == before[i]:
                count += 1  # each swap counted from both sides
    return count


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", type=int)
    ap.add_argument("--minutes", type=float)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out")
    ap.add_argument("--memory-figure", metavar="DIR",
                    help="only draw DIR/soak_memory.png from the DIR/rss_samples.json of an earlier run, and exit")
    ap.add_argument("--shield", choices=["none", "cs-pibt", "distributed"], default="none")
    ap.add_argument("--malloc", choices=MALLOCS, default="jemalloc", help="every process's allocator (dcc-swarm's)")
    ap.add_argument("--policy", default=str(ROOT / "models" / "dcc_policy.pt"))
    ap.add_argument("--map-size", type=int, default=0, help="0: about one agent per 10 cells")
    ap.add_argument("--max-steps", type=int, default=64, help="steps per episode (episodes run back to back)")
    ap.add_argument("--step-deadline", type=float, default=3.0)
    ap.add_argument("--wait-timeout", type=float, default=0.5)
    ap.add_argument("--lost-after", type=int, default=2)
    ap.add_argument("--fault-every", type=float, nargs=2, default=[20.0, 40.0], metavar=("MIN_S", "MAX_S"))
    ap.add_argument("--discovery-kills", type=int, default=3, help="discovery-server kills, evenly spread")
    ap.add_argument("--launcher-kills", type=int, default=2, help="SIGKILLs of the agents' launcher, evenly spread")
    ap.add_argument("--kinds", nargs="+", choices=KINDS, default=KINDS, help="the fault kinds to apply")
    ap.add_argument("--settle", type=float, default=75.0,
                    help="no fault in the last this many seconds (above the slowest bound: the last is judged)")
    ap.add_argument("--start-timeout", type=float, default=300.0)
    ap.add_argument("--domain", type=int, default=60, help="ROS_DOMAIN_ID of the run")
    ap.add_argument("--rss-every", type=float, default=10.0, help="seconds between RSS samples")
    ap.add_argument("--rss-min-span", type=float, default=600.0,
                    help="an agent process's RSS series counts for the growth invariant when it spans this long")
    ap.add_argument("--rss-warmup", type=float, default=600.0,
                    help="seconds of an agent process's life before its RSS growth counts: it touches its forked pages "
                         "in its first minute, and grows while it meets its peers (their discovery data, the pools and "
                         "writer histories sized by the swarm) up to a bound")
    ap.add_argument("--rss-limit", type=float, default=5.0, help="MiB per hour")
    ap.add_argument("--heap-stats", action="store_true",
                    help="every process writes malloc's figures to OUT/heap_stats; soak.json adds live-memory growth")
    args = ap.parse_args(argv)
    if args.memory_figure:
        return memory_figure(Path(args.memory_figure), args.rss_warmup)
    missing = [f"--{name}" for name in ("agents", "minutes", "out") if getattr(args, name) is None]
    if missing:
        ap.error(f"the following arguments are required: {', '.join(missing)}")
    try:
        malloc_env({}, args.malloc)
    except ValueError as err:
        ap.error(str(err))
    soak = Soak(args)
    soak.wall0 = time.time() - soak.now()

    def on_signal(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_signal)
    try:
        return soak.run()
    except KeyboardInterrupt:
        soak.teardown()
        return 130


if __name__ == "__main__":
    sys.exit(main())

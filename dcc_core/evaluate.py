"""``dcc-eval``: run a policy on test sets and report the paper's metrics per setting.

    dcc-eval --policy PATH|expert|follow --test-set FILE [FILE ...] [--cases N]
    dcc-eval --policy PATH|expert|follow --map FILE.map --scen FILE.scen [FILE.scen ...] --agents 8 16 32 64
             [--comm-mode dcc|rr-n2|none] [--form batched|per-agent] [--json OUT] [--trace OUT.jsonl]
             [--workers K] [--max-steps T] [--expert-time-limit S] [--no-progress]
             [--shield none|cs-pibt|distributed] [--shield-stall-steps K] [--shield-top-priority]
             [--shield-rescue-after R] [--shield-rescue-steps H]
             [--shield-flood-rounds F] [--shield-commit-depth C] [--shield-message-loss P]

Metrics per test set (the paper's): success rate (every agent on its goal before the step limit: 256 on
maps up to 40x40, 386 beyond), average steps (a failed case counts the limit) and average
communication count (request pairs per episode). ``--map``/``--scen`` run MovingAI benchmarks
(``dcc_core.data.maps``): one set per ``--agents`` count, one case per scenario (its first N agents); the step
limit goes by the map's size (``dcc_core.world.mapf.default_max_steps``) unless ``--max-steps``.

Policies implement ``EpisodePolicy`` (``reset`` per case, ``act`` per step returning actions and
request pairs): a learned TorchScript policy or authors' state_dict (``dcc_core.policy.load_any_policy``),
or the built-ins
``expert`` (the centralized plan of ``dcc_core.planning.expert.solve``, executed step by step; no plan within
the time limit counts as a failure) and ``follow`` (each agent steps along its own shortest path,
ties broken by action order, no coordination).

Outputs: a markdown table on stdout; with ``--json OUT``, OUT holds one JSON object for one test set
or a list of objects (one per set, in the order given) for several, and OUT's stem gets a ``.md``
table and a ``.png`` plot beside it. ``--trace OUT.jsonl`` writes the shared per-step trace
(``dcc_core.data.trace``); with several test sets each gets its own file, ``OUT.<set name>.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from dcc_core.data import testsets
from dcc_core.data.trace import TraceStep, TraceWriter
from dcc_core.episode import Episode
from dcc_core.planning import expert
from dcc_core.planning.shield import ShieldConfig, add_shield_arguments, shield_config
from dcc_core.policy.protocol import COMM_MODES
from dcc_core.world.grid import ACTIONS, STAY, UNREACHABLE
from dcc_core.world.mapf import MAPFWorld, TaskSource, default_max_steps, fov_neighbours
from dcc_core.world.tasks import task_source

BUILTIN_POLICIES = ("expert", "follow")
FORMS = ("batched", "per-agent")
NO_REQUESTS = np.zeros((0, 2), dtype=np.int64)


class NoPlanError(Exception):
    """Raised by ``EpisodePolicy.reset`` when the policy cannot play the case: it counts as a failure."""


class EpisodePolicy(Protocol):
    def reset(self, world: MAPFWorld) -> None:
        """Start a case (hidden state to zeros, plan, ...); may raise NoPlanError."""

    def act(self, world: MAPFWorld) -> tuple[np.ndarray, np.ndarray]:
        """Actions int64 (n,) for the current step and its request pairs int64 (r, 2) [requester, receiver]."""


def shortest_path_actions(goal_distances: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Per agent, the first action (in action order) that lowers its BFS distance to goal; stay on goal."""
    num_agents = len(positions)
    rows, cols = goal_distances.shape[1:]
    neighbours = positions[:, None, :] + ACTIONS[None, :STAY, :]  # (n, 4, 2)
    inside = (neighbours.view(np.uint64) < np.array([rows, cols], dtype=np.uint64)).all(axis=2)
    safe = np.where(inside[..., None], neighbours, positions[:, None, :])
    agent = np.arange(num_agents)[:, None]
    neighbour_dist = np.where(inside, goal_distances[agent, safe[..., 0], safe[..., 1]], UNREACHABLE)
    current = goal_distances[np.arange(num_agents), positions[:, 0], positions[:, 1]]
    better = neighbour_dist < current[:, None]
    return np.where(better.any(axis=1), better.argmax(axis=1), STAY).astype(np.int64)


class FollowPolicy:
    """Uncoordinated shortest paths: the baseline every coordinated policy must beat."""

    def reset(self, world: MAPFWorld) -> None:
        pass

    def act(self, world: MAPFWorld) -> tuple[np.ndarray, np.ndarray]:
        return shortest_path_actions(world.goal_distances, world.positions), NO_REQUESTS


class ExpertPolicy:
    """Executes the centralized plan of ``dcc_core.planning.expert.solve`` (no communication)."""

    def __init__(self, time_limit_s: float) -> None:
        self.time_limit_s = time_limit_s
        self._plan: np.ndarray | None = None
        self._actions: np.ndarray | None = None

    def reset(self, world: MAPFWorld) -> None:
        plan = expert.solve(world.grid, world.positions, world.goals, world.max_steps, self.time_limit_s)
        if plan is None:
            raise NoPlanError(f"no plan within {self.time_limit_s} s")
        self._plan = plan
        self._actions = expert.plan_actions(plan)

    def act(self, world: MAPFWorld) -> tuple[np.ndarray, np.ndarray]:
        assert self._plan is not None and self._actions is not None, "act() before reset()"
        # The plan promises legality under the world rules; a deviation is a planner bug, not a failure.
        if not np.array_equal(world.positions, self._plan[world.t]):
            raise RuntimeError(f"expert plan diverged from the world at step {world.t}")
        return self._actions[world.t], NO_REQUESTS


class ReplanningExpertPolicy:
    """Lifelong reference: LaCAM (``expert.solve``) from the current configuration whenever a goal changed,
    executed step by step until the next change; no plan within the time limit: every agent stays."""

    def __init__(self, time_limit_s: float, horizon: int = 256) -> None:
        self.time_limit_s = time_limit_s
        self.horizon = horizon
        self.replans = 0
        self.failed_replans = 0
        self._goals: np.ndarray | None = None
        self._actions: np.ndarray | None = None
        self._plan: np.ndarray | None = None
        self._offset = 0

    def reset(self, world: MAPFWorld) -> None:
        self._goals = None
        self.replans = self.failed_replans = 0

    def act(self, world: MAPFWorld) -> tuple[np.ndarray, np.ndarray]:
        on_plan = (self._plan is not None and self._offset < len(self._actions)
                   and np.array_equal(self._plan[self._offset], world.positions))
        if self._goals is None or not np.array_equal(self._goals, world.goals) or not on_plan:
            self._goals = world.goals.copy()
            self.replans += 1
            plan = expert.solve(world.grid, world.positions, world.goals, self.horizon, self.time_limit_s)
            if plan is None or len(plan) < 2:
                self.failed_replans += 1
                self._plan = self._actions = None
                return np.full(world.num_agents, STAY, dtype=np.int64), NO_REQUESTS
            self._plan, self._actions, self._offset = plan, expert.plan_actions(plan), 0
        actions = self._actions[self._offset]
        self._offset += 1
        return actions.copy(), NO_REQUESTS


class LearnedPolicy:
    """A TorchScript DCC policy, batched (``step_batched``) or per agent (propose/answer/decide)."""

    def __init__(self, path: str, comm_mode: str | None, form: str | None) -> None:
        import torch  # only learned policies need torch; keeps the built-ins light in every worker

        from dcc_core.policy import configure_determinism, load_any_policy, per_agent_step

        # One intra-op thread (one process per core already) and deterministic kernels, so a trace
        # matches the ROS swarm's bit for bit. A policy file, or a state_dict in the authors' format
        # (their 128000.pth) converted on the fly; anything else, or a file whose observation shape or
        # format version differs from this world's, is refused with a one-line error.
        configure_determinism(1)
        self.policy = load_any_policy(path, comm_mode or "dcc")
        self.comm_mode = comm_mode or str(self.policy.comm_mode)
        self.form = form or "batched"
        self._torch = torch
        self._per_agent_step = per_agent_step if self.form == "per-agent" else None
        self._hidden = None
        self.last_q: np.ndarray | None = None  # (n, 5) Q values of the last step: a shield's preferences

    def reset(self, world: MAPFWorld) -> None:
        self._hidden = self._torch.zeros(world.num_agents, int(self.policy.hidden_size))

    def act(self, world: MAPFWorld) -> tuple[np.ndarray, np.ndarray]:
        torch = self._torch
        obs, last_action = world.observe()
        inputs = (torch.from_numpy(obs).float(), torch.from_numpy(last_action),
                  torch.from_numpy(world.positions), self._hidden, self.comm_mode)
        with torch.inference_mode():
            if self._per_agent_step is None:
                actions, q, requests, self._hidden = self.policy.step_batched(*inputs)
            else:
                actions, q, requests, self._hidden = self._per_agent_step(self.policy, *inputs)
        self.last_q = q.numpy()
        return actions.numpy().astype(np.int64), requests.numpy().astype(np.int64).reshape(-1, 2)


@dataclass(frozen=True)
class PolicySpec:
    """What a worker process needs to build its own copy of the policy."""

    name: str  # "expert", "follow" or a TorchScript path
    comm_mode: str | None = None
    form: str | None = None
    expert_time_limit_s: float = 10.0
    shield: ShieldConfig = ShieldConfig()  # learned policies only: their Q values are the preferences
    tasks: str | None = None  # lifelong MAPF: "seeded" or a task file (dcc_core.world.tasks); None: one-shot
    task_seed: int = 0

    @property
    def builtin(self) -> bool:
        return self.name in BUILTIN_POLICIES


def make_policy(spec: PolicySpec) -> EpisodePolicy:
    if spec.name == "follow":
        return FollowPolicy()
    if spec.name == "expert":
        limit = spec.expert_time_limit_s
        return ReplanningExpertPolicy(limit) if spec.tasks else ExpertPolicy(limit)
    if not Path(spec.name).is_file():
        raise ValueError(
            f"unknown policy {spec.name!r}: not a file, nor a built-in policy ({', '.join(BUILTIN_POLICIES)})"
        )
    return LearnedPolicy(spec.name, spec.comm_mode, spec.form)


@dataclass(frozen=True)
class CaseResult:
    case: int
    success: bool
    steps: int  # the step limit for a failed case
    requests: int
    compute_s: float  # wall time of the case in its process
    trace: list[TraceStep] | None = None
    shield_changes: int = 0  # actions the shield changed (applied != proposed)
    shield_rescued_steps: int = 0  # steps the shield executed from a rescue plan
    # The distributed shield's traffic (0 for the others) and its audit: vertex or swap conflicts executed.
    shield_messages: int = 0
    shield_bytes: int = 0
    shield_rounds: tuple[int, ...] = ()  # per step
    conflicts: int = 0
    local_plans: int = 0  # distributed: rescue plans agents made for their neighbourhood
    planned_agent_steps: int = 0  # distributed: agent-steps moved by such a plan
    dcc_messages: int = 0  # distributed: DCC's own messages (a request or decline per FOV pair, a reply per request)
    goals_reached: tuple[int, ...] = ()  # lifelong: per agent
    reached_log: tuple[tuple[int, int, tuple[int, int]], ...] = ()  # lifelong: (step, agent, goal) per goal reached


def run_case(policy: EpisodePolicy, case: int, grid: np.ndarray, starts: np.ndarray, goals: np.ndarray,
             record_trace: bool = False, max_steps: int | None = None,
             shield: ShieldConfig | None = None, tasks: TaskSource | None = None) -> CaseResult:
    """Play one case until every agent is on its goal or the step limit (default: the paper's).

    With a shield, the policy's actions are its proposals: the shield turns them (through the policy's Q
    values, ``last_q``) into the applied ones, which the world's rules then never need to undo."""
    started = time.perf_counter()
    episode = Episode(grid, starts, goals, max_steps, shield, tasks)
    world = episode.world
    trace: list[TraceStep] | None = [] if record_trace else None
    try:
        policy.reset(world)
    except NoPlanError:
        return CaseResult(case, False, world.max_steps, 0, time.perf_counter() - started, trace)
    dcc_messages = 0
    while not episode.over:
        actions, requests = policy.act(world)
        step = episode.step(actions, getattr(policy, "last_q", None), requests)
        if episode.conflicts.count and not episode.distributed:  # the central shield promises conflict-free moves
            raise RuntimeError(f"shielded step {step.t} of case {case} collided")
        if episode.distributed:
            dcc_messages += sum(len(ids) for ids, _ in fov_neighbours(step.positions)) + len(requests)
        if trace is not None:
            trace.append(step.trace_step)
    guard = episode.shield
    traffic = getattr(guard, "step_stats", [])
    return CaseResult(case, world.done, episode.steps, episode.requests, time.perf_counter() - started, trace,
                      episode.shield_changes, episode.shield_rescued_steps,
                      sum(t.messages for t in traffic), sum(t.bytes for t in traffic),
                      tuple(t.rounds for t in traffic), episode.conflicts.count, getattr(guard, "local_plans", 0),
                      getattr(guard, "planned_agent_steps", 0), dcc_messages,
                      tuple(world.goals_reached.tolist()) if tasks is not None else (), tuple(world.reached_log))


# Each worker process builds its policy once (a TorchScript load is too slow to repeat per case).
_worker_policy: EpisodePolicy | None = None
_worker_shield: ShieldConfig | None = None
_worker_tasks: TaskSource | None = None


def _init_worker(spec: PolicySpec) -> None:
    global _worker_policy, _worker_shield, _worker_tasks
    _worker_policy = make_policy(spec)
    _worker_shield = spec.shield
    _worker_tasks = make_tasks(spec)


def make_tasks(spec: PolicySpec) -> TaskSource | None:
    """The lifelong task source of ``spec`` (None: one-shot MAPF)."""
    return None if spec.tasks is None else task_source(spec.tasks, spec.task_seed)


def _run_task(task: tuple[int, int, np.ndarray, np.ndarray, np.ndarray, bool, int | None]) -> tuple[int, CaseResult]:
    set_index, *case_args = task
    assert _worker_policy is not None
    return set_index, run_case(_worker_policy, *case_args, shield=_worker_shield, tasks=_worker_tasks)


@dataclass(frozen=True)
class TestSet:
    path: Path
    cases: list[testsets.Case]
    name: str | None = None  # a set built from a map and scenarios: "{map stem}_{n}agents"

    @property
    def label(self) -> str:
        return self.name or self.path.name.removesuffix(".gz").removesuffix(".pth")

    @property
    def map_size(self) -> int:
        return int(max(self.cases[0][0].shape))

    @property
    def map_shape(self) -> tuple[int, int]:
        return tuple(int(v) for v in self.cases[0][0].shape)

    @property
    def num_agents(self) -> int:
        return int(self.cases[0][1].shape[0])


def summarize(test_set: TestSet, results: Sequence[CaseResult], spec: PolicySpec,
              comm_mode: str, form: str | None, max_steps: int | None = None) -> dict:
    """The JSON record of one test set; key names up to ``avg_requests`` are a contract."""
    parsed = testsets.parse_testset_filename(test_set.path)
    density = parsed[2] if parsed else float(np.mean([c[0].mean() for c in test_set.cases]))
    return {
        "test_set": test_set.name or str(test_set.path),
        "policy": spec.name,
        "comm_mode": comm_mode,
        "cases": len(results),
        "success_rate": float(np.mean([r.success for r in results])),
        "avg_steps": float(np.mean([r.steps for r in results])),
        "avg_requests": float(np.mean([r.requests for r in results])),
        "form": form,
        "map_size": test_set.map_size,
        "num_agents": test_set.num_agents,
        "density": density,
        "max_steps": max_steps or default_max_steps(*test_set.map_shape),
        "map_shape": list(test_set.map_shape),
        "successes": int(sum(r.success for r in results)),
        "avg_case_s": float(np.mean([r.compute_s for r in results])),
        "shield": spec.shield.name,
        "shield_stall_steps": spec.shield.stall_steps,
        "shield_top_priority": spec.shield.top_priority,
        "avg_shield_changes": float(np.mean([r.shield_changes for r in results])),
        "shield_rescue_after": spec.shield.rescue_after,
        "shield_rescue_steps": spec.shield.rescue_steps,
        "avg_shield_rescued_steps": float(np.mean([r.shield_rescued_steps for r in results])),
        **(_distributed_summary(results, spec.shield) if spec.shield.name == "distributed" else {}),
        **(_lifelong_summary(results, spec, max_steps) if spec.tasks is not None else {}),
        "conflicts": int(sum(r.conflicts for r in results)),
        "per_case": [{"case": r.case, "success": r.success, "steps": r.steps, "requests": r.requests}
                     for r in results],
    }


def _lifelong_summary(results: Sequence[CaseResult], spec: PolicySpec, steps: int | None) -> dict:
    """Lifelong MAPF: goals reached per step (all agents; per agent), per case and over the cases."""
    per_case = [sum(r.goals_reached) / r.steps for r in results]
    agents = max(len(results[0].goals_reached), 1) if results else 1
    goals = sum(sum(r.goals_reached) for r in results)
    return {
        "lifelong": True,
        "tasks": spec.tasks,
        "task_seed": spec.task_seed,
        "steps": steps,
        "throughput": float(np.mean(per_case)),
        "throughput_per_agent": float(np.mean(per_case)) / agents,
        "goals_reached": int(goals),
        "avg_goals_reached": goals / max(len(results), 1),
        "requests_per_goal": sum(r.requests for r in results) / max(goals, 1),
        "per_case_lifelong": [{"case": r.case, "goals_reached": sum(r.goals_reached), "throughput": t,
                               "goals_reached_per_agent": list(r.goals_reached)} for r, t in zip(results, per_case,
                                                                                                  strict=True)],
    }


def _distributed_summary(results: Sequence[CaseResult], shield: ShieldConfig) -> dict:
    """The distributed shield's settings and traffic per executed step (all cases pooled)."""
    steps = max(sum(len(r.shield_rounds) for r in results), 1)
    rounds = np.concatenate([np.asarray(r.shield_rounds, dtype=np.float64) for r in results]) \
        if any(r.shield_rounds for r in results) else np.zeros(1)
    return {
        "shield_flood_rounds": shield.flood_rounds,
        "shield_commit_depth": shield.commit_depth,
        "shield_message_loss": shield.message_loss,
        "shield_messages_per_step": sum(r.shield_messages for r in results) / steps,
        "dcc_messages_per_step": sum(r.dcc_messages for r in results) / steps,
        "shield_bytes_per_step": sum(r.shield_bytes for r in results) / steps,
        "shield_rounds_mean": float(rounds.mean()),
        "shield_rounds_p99": float(np.percentile(rounds, 99)),
        "avg_shield_local_plans": float(np.mean([r.local_plans for r in results])),
        "avg_shield_planned_agent_steps": float(np.mean([r.planned_agent_steps for r in results])),
    }


def markdown_table(records: Sequence[dict]) -> str:
    if records and records[0].get("lifelong"):
        lines = ["| test set | map | agents | cases | steps | throughput | goals reached | requests per goal |",
                 "|---|---|---|---|---|---|---|---|"]
        for r in records:
            rows, cols = r["map_shape"]
            lines.append(f"| {Path(r['test_set']).name} | {cols}x{rows} | {r['num_agents']} | {r['cases']} "
                         f"| {r['steps']} | {r['throughput']:.3f} | {r['goals_reached']} "
                         f"| {r['requests_per_goal']:.2f} |")
        return "\n".join(lines) + "\n"
    lines = ["| test set | map | agents | cases | success rate | avg steps | avg requests |",
             "|---|---|---|---|---|---|---|"]
    for r in records:
        rows, cols = r.get("map_shape", (r["map_size"], r["map_size"]))  # printed width x height
        lines.append(f"| {Path(r['test_set']).name} | {cols}x{rows} | {r['num_agents']} "
                     f"| {r['cases']} | {r['success_rate']:.3f} | {r['avg_steps']:.2f} | {r['avg_requests']:.2f} |")
    return "\n".join(lines) + "\n"


def plot(records: Sequence[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    fig, (ax_success, ax_steps) = plt.subplots(1, 2, figsize=(10, 4))
    for map_size in sorted({r["map_size"] for r in records}):
        rows = sorted((r for r in records if r["map_size"] == map_size), key=lambda r: r["num_agents"])
        agents = [r["num_agents"] for r in rows]
        label = f"{map_size}x{map_size}"
        ax_success.plot(agents, [r["success_rate"] for r in rows], marker="o", label=label)
        ax_steps.plot(agents, [r["avg_steps"] for r in rows], marker="o", label=label)
    agent_counts = sorted({r["num_agents"] for r in records})
    for ax, ylabel in ((ax_success, "success rate"), (ax_steps, "average steps")):
        ax.set_xscale("log", base=2)
        ax.set_xticks(agent_counts, [str(n) for n in agent_counts])
        ax.minorticks_off()
        ax.set_xlabel("agents")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend()
    ax_success.set_ylim(-0.02, 1.02)
    fig.suptitle(f"policy {Path(records[0]['policy']).name}, comm mode {records[0]['comm_mode']}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def trace_paths(trace: Path, sets: Sequence[TestSet]) -> list[Path]:
    if len(sets) == 1:
        return [trace]
    return [trace.with_name(f"{trace.stem}.{s.label}{trace.suffix or '.jsonl'}") for s in sets]


def evaluate(spec: PolicySpec, sets: Sequence[TestSet], workers: int, trace: Path | None = None,
             progress: bool = True, max_steps: int | None = None) -> list[dict]:
    """Run every case of every set; return one summary record per set.

    ``max_steps`` overrides the paper's step limit (256 on maps up to 40x40, 386 beyond)."""
    from tqdm import tqdm

    probe = make_policy(spec)  # fails fast (unknown name, bad file) before any worker starts
    tasks = make_tasks(spec)
    comm_mode = "none" if spec.builtin else probe.comm_mode
    form = None if spec.builtin else probe.form
    work = [(k, i, *case, trace is not None, max_steps) for k, s in enumerate(sets) for i, case in enumerate(s.cases)]
    writers = None
    if trace is not None:
        writers = []
        for path in trace_paths(trace, sets):
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text("")  # TraceWriter appends: start from an empty file
            writers.append(TraceWriter(path))
    results: list[list[CaseResult]] = [[] for _ in sets]
    workers = max(1, min(workers, len(work)))
    bar = tqdm(total=len(work), desc=f"dcc-eval {Path(spec.name).name}", unit="case", disable=not progress)
    pool = None
    try:
        if workers == 1:  # in this process, with the policy already built
            outcomes = ((task[0], run_case(probe, *task[1:], shield=spec.shield, tasks=tasks)) for task in work)
        else:
            # spawn: workers start clean (no forked torch threads or locks from this process).
            pool = multiprocessing.get_context("spawn").Pool(workers, _init_worker, (spec,))
            outcomes = pool.imap(_run_task, work)  # in order, so traces come out case by case
        for set_index, result in outcomes:
            results[set_index].append(result)
            if writers is not None:
                for step, positions, actions, rewards, requests, proposed in result.trace:
                    writers[set_index].write(result.case, step, positions, actions, rewards, requests,
                                             proposed)
            bar.update()
    finally:
        bar.close()
        if pool is not None:
            pool.terminate()
        for writer in writers or []:
            writer.close()
    return [summarize(s, results[k], spec, comm_mode, form, max_steps) for k, s in enumerate(sets)]


class _OneLineErrorParser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's default prints the whole usage first
        self.exit(2, f"{self.prog}: error: {message}\n")


def _int_at_least(minimum: int, what: str) -> Callable[[str], int]:
    """An argparse type: an integer >= ``minimum``, else a one-line error naming ``what`` it must be."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
        return value
    return parse


_positive_int = _int_at_least(1, "a positive integer")
_non_negative_int = _int_at_least(0, "a non-negative integer")


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = _OneLineErrorParser(prog="dcc-eval", description="Evaluate a MAPF policy on test sets.")
    parser.add_argument("--policy", required=True, help="TorchScript policy file, or 'expert' or 'follow'")
    parser.add_argument("--test-set", type=Path, nargs="+", help="test-set files (.pth, .pth.gz)")
    parser.add_argument("--map", type=Path, help="a MovingAI .map (with --scen and --agents)")
    parser.add_argument("--scen", type=Path, nargs="+", help="MovingAI .scen files: one case each")
    parser.add_argument("--agents", type=_positive_int, nargs="+", help="with --map: the first N agents of each "
                        "scenario, one set per N")
    parser.add_argument("--cases", type=_positive_int, help="evaluate only the first N cases of each set")
    parser.add_argument("--comm-mode", choices=COMM_MODES, help="learned policies: default the policy's own")
    parser.add_argument("--form", choices=FORMS, help="learned policies: batched (default) or per-agent")
    parser.add_argument("--json", type=Path, help="write the results (and a .md table, a .png plot beside)")
    parser.add_argument("--trace", type=Path, help="write the per-step trace (JSON lines)")
    parser.add_argument("--workers", type=_positive_int, default=os.cpu_count() or 1, help="processes")
    parser.add_argument("--expert-time-limit", type=_positive_float, default=10.0,
                        help="seconds the expert may plan each case (default 10)")
    parser.add_argument("--max-steps", type=_positive_int,
                        help="step limit per case (default the paper's: 256 up to 40x40 maps, 386 beyond)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_shield_arguments(parser)
    parser.add_argument("--shield-message-loss", type=float, default=0.0,
                        help="distributed: drop this share of the shield's messages at random (seeded)")
    parser.add_argument("--lifelong", action="store_true",
                        help="lifelong MAPF: an agent on its goal gets its next one; each case runs --steps steps "
                             "and reports throughput (goals reached per step)")
    parser.add_argument("--steps", type=_positive_int, help="with --lifelong: the steps of each case")
    parser.add_argument("--tasks", default="seeded",
                        help="with --lifelong: 'seeded' (random free cells, default) or a task file "
                             "({\"tasks\": [[[x, y], ...], ...]}, one goal list per agent)")
    parser.add_argument("--task-seed", type=_non_negative_int, default=0, help="with --tasks seeded: the seed")
    from dcc_core import pogema

    pogema.add_arguments(parser)  # --pogema CONFIG.yaml [--maps N]: a POGEMA benchmark config
    return parser


def load_sets(paths: Sequence[Path], cases: int | None) -> list[TestSet]:
    sets = []
    for path in paths:
        loaded = testsets.load(path)
        if cases is not None:
            if cases > len(loaded):
                raise ValueError(f"--cases {cases} exceeds the {len(loaded)} cases of {path}")
            loaded = loaded[:cases]
        sets.append(TestSet(path, loaded))
    return sets


def scenario_sets(map_path: Path, scen_paths: Sequence[Path], agent_counts: Sequence[int],
                  cases: int | None) -> list[TestSet]:
    """One set per agent count: every scenario's first N agents on the map (the MovingAI convention)."""
    from dcc_core.data import maps

    grid = maps.read_movingai_map(map_path)
    scenarios = [maps.read_scenario(path) for path in scen_paths[:cases]]
    return [TestSet(map_path, [maps.scenario_case(grid, s, n) for s in scenarios], f"{map_path.stem}_{n}agents")
            for n in agent_counts]


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        shield = shield_config(args, message_loss=args.shield_message_loss)
    except ValueError as err:
        parser.error(str(err))
    if args.pogema is not None:
        if args.test_set is not None or args.map is not None or args.lifelong:
            parser.error("--pogema runs a POGEMA config (lifelong if its on_target is restart): no --test-set, "
                         "--map or --lifelong")
        from dcc_core import pogema

        return pogema.run_cli(args, shield)
    if args.maps is not None:
        parser.error("--maps goes with --pogema")
    if args.lifelong and args.steps is None:
        args.steps = args.max_steps  # the step limit of a one-shot case is the length of a lifelong one
    elif args.lifelong and args.max_steps not in (None, args.steps):
        parser.error(f"--steps {args.steps} and --max-steps {args.max_steps} disagree")
    if args.lifelong != (args.steps is not None):
        parser.error("--lifelong needs --steps N (and --steps goes with --lifelong)")
    spec = PolicySpec(args.policy, args.comm_mode, args.form, args.expert_time_limit, shield,
                      args.tasks if args.lifelong else None, args.task_seed)
    if args.lifelong:
        args.max_steps = args.steps
    if spec.builtin and (args.comm_mode or args.form or args.shield != "none"):
        parser.error(f"--comm-mode, --form and --shield apply to learned policies, not to the built-in {spec.name!r}")
    if (args.test_set is None) == (args.map is None):
        parser.error("give --test-set FILE..., or --map FILE.map --scen FILE.scen... --agents N...")
    if args.map is not None and (not args.scen or not args.agents):
        parser.error("--map needs --scen and --agents")
    if args.map is None and (args.scen or args.agents):
        parser.error("--scen and --agents go with --map")
    try:
        sets = (load_sets(args.test_set, args.cases) if args.test_set is not None
                else scenario_sets(args.map, args.scen, args.agents, args.cases))
        records = evaluate(spec, sets, args.workers, args.trace, not args.no_progress, args.max_steps)
    except (ValueError, OSError) as error:
        message = f"{error.filename}: {error.strerror}" if isinstance(error, OSError) and error.strerror else error
        print(f"dcc-eval: error: {message}", file=sys.stderr)
        return 1
    table = markdown_table(records)
    print(table, end="")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = records[0] if len(records) == 1 else records
        args.json.write_text(json.dumps(payload, indent=1) + "\n")
        args.json.with_suffix(".md").write_text(table)
        plot(records, args.json.with_suffix(".png"))
    return 0


__all__ = [
    "CaseResult",
    "EpisodePolicy",
    "ExpertPolicy",
    "FollowPolicy",
    "LearnedPolicy",
    "NoPlanError",
    "PolicySpec",
    "evaluate",
    "main",
    "make_policy",
    "run_case",
    "shortest_path_actions",
]

if __name__ == "__main__":
    raise SystemExit(main())

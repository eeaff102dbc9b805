#!/usr/bin/env python
"""Benchmark the centralized expert (``dcc_core.planning.expert.solve``, LaCAM) against plain PIBT.

For every agent count it solves the cases of ``{m}length_{n}agents_{d}density.pth`` in ``--testsets``
(``.pth`` or ``.pth.gz``; where neither exists, ``--cases`` instances drawn by ``dcc_core.data.instances`` from a fixed
seed, said so in the table), replays every plan through ``dcc_core.world.mapf.resolve_moves`` and prints a
markdown table: success rate, average steps (a failure counts the episode limit, as in the paper),
median / p95 solve time, and the paper's centralized ODrM* steps for reference.

    .venv/bin/python scripts/bench_expert.py --cases 200 --workers 2
    .venv/bin/python scripts/bench_expert.py --map-size 80 --agents 4 8 16 32 64 128 --methods lacam pibt
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dcc_core.data import testsets
from dcc_core.data.instances import random_instance
from dcc_core.planning import expert
from dcc_core.world.grid import distance_maps
from dcc_core.world.mapf import default_max_steps, resolve_moves

# Paper, Table "average steps", density 0.3: the centralized ODrM* on 40x40 and 80x80 maps.
ODRM_STEPS = {
    40: {4: 50.00, 8: 52.17, 16: 59.78, 32: 67.39, 64: 82.60},
    80: {4: 93.40, 8: 104.92, 16: 114.75, 32: 121.31, 64: 134.42, 128: 143.84},
}
METHODS = ("lacam", "pibt", "pibt+swap")
Case = tuple[np.ndarray, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class BenchConfig:
    map_size: int = 40
    density: float = 0.3
    agents: tuple[int, ...] = (4, 8, 16, 32, 64)
    cases: int = 200
    workers: int = 1
    time_limit_s: float = 10.0
    testsets: Path = Path("data/testsets")
    seed: int = 0
    methods: tuple[str, ...] = METHODS


def load_cases(cfg: BenchConfig, num_agents: int) -> tuple[list[Case], str]:
    """The setting's test set file if it exists, else generated cases; and where they came from."""
    for compressed in (False, True):
        path = cfg.testsets / testsets.testset_filename(cfg.map_size, num_agents, cfg.density, compressed)
        if path.exists():
            return list(testsets.load(path))[: cfg.cases], path.name
    rng = np.random.default_rng([cfg.seed, cfg.map_size, num_agents])
    cases = [random_instance(rng, cfg.map_size, num_agents, cfg.density) for _ in range(cfg.cases)]
    return cases, f"generated, seed {cfg.seed}"


def replay_is_legal(grid: np.ndarray, plan: np.ndarray, goals: np.ndarray) -> bool:
    """The plan, executed action by action by the world's rules, has no collision and ends on the goals."""
    positions = plan[0]
    for actions in expert.plan_actions(plan):
        positions, collided = resolve_moves(grid, positions, actions)
        if collided.any():
            return False
    return bool((positions == plan[-1]).all() and (positions == goals).all())


def run_case(method: str, case: Case, max_steps: int, time_limit_s: float) -> tuple[int | None, float, bool]:
    """(steps or None, seconds, legal) for one case."""
    grid, starts, goals = case
    begin = time.perf_counter()
    if method == "lacam":
        plan = expert.solve(grid, starts, goals, max_steps, time_limit_s)
    else:
        plan = expert.pibt_solve(grid, starts, goals, max_steps, time_limit_s, swap=method == "pibt+swap")
    seconds = time.perf_counter() - begin
    if plan is None:
        return None, seconds, True
    return len(plan) - 1, seconds, replay_is_legal(grid, plan, goals)


def _run_case_star(args: tuple[str, Case, int, float]) -> tuple[int | None, float, bool]:
    return run_case(*args)


def lower_bound(case: Case) -> int:
    """Makespan lower bound: the longest single-agent shortest path."""
    grid, starts, goals = case
    dist = distance_maps(grid, goals)
    return int(dist[np.arange(len(goals)), starts[:, 0], starts[:, 1]].max())


def bench(cfg: BenchConfig) -> tuple[list[str], int]:
    """Markdown table lines and the number of illegal plans found."""
    max_steps = default_max_steps(cfg.map_size)
    lines = [
        f"{cfg.map_size}x{cfg.map_size}, density {cfg.density}, episode limit {max_steps}, "
        f"time limit {cfg.time_limit_s:g} s, {cfg.workers} worker(s)",
        "",
        "| agents | cases | method | success | avg steps | ODrM* steps | lower bound | median s | p95 s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    illegal = 0
    with ProcessPoolExecutor(max_workers=cfg.workers) as pool:
        for num_agents in cfg.agents:
            cases, source = load_cases(cfg, num_agents)
            bound = np.mean([lower_bound(c) for c in cases])
            odrm = ODRM_STEPS.get(cfg.map_size, {}).get(num_agents)
            for method in cfg.methods:
                jobs = [(method, case, max_steps, cfg.time_limit_s) for case in cases]
                results = list(pool.map(_run_case_star, jobs, chunksize=4))
                steps = np.array([max_steps if s is None else s for s, _, _ in results], dtype=np.float64)
                seconds = np.array([t for _, t, _ in results])
                illegal += sum(not ok for _, _, ok in results)
                success = np.mean([s is not None for s, _, _ in results])
                lines.append(
                    f"| {num_agents} | {len(cases)} ({source}) | {method} | {100 * success:.1f}% "
                    f"| {steps.mean():.2f} | {'-' if odrm is None else f'{odrm:.2f}'} | {bound:.2f} "
                    f"| {np.median(seconds):.3f} | {np.percentile(seconds, 95):.3f} |"
                )
                print(lines[-1], file=sys.stderr, flush=True)  # progress
    return lines, illegal


def parse_args(argv: list[str] | None) -> BenchConfig:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=200, help="cases per setting (default 200)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--agents", type=int, nargs="+", default=[4, 8, 16, 32, 64])
    parser.add_argument("--map-size", type=int, default=40)
    parser.add_argument("--density", type=float, default=0.3)
    parser.add_argument("--time-limit", type=float, default=10.0, help="seconds per instance (default 10)")
    parser.add_argument("--testsets", type=Path, default=Path("data/testsets"))
    parser.add_argument("--seed", type=int, default=0, help="seed of generated cases (no test set file)")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    args = parser.parse_args(argv)
    if args.cases < 1 or args.workers < 1 or args.time_limit <= 0:
        parser.error("--cases and --workers must be >= 1 and --time-limit > 0")
    return BenchConfig(map_size=args.map_size, density=args.density, agents=tuple(args.agents),
                       cases=args.cases, workers=args.workers, time_limit_s=args.time_limit,
                       testsets=args.testsets, seed=args.seed, methods=tuple(args.methods))


def main(argv: list[str] | None = None) -> int:
    cfg = parse_args(argv)
    try:
        lines, illegal = bench(cfg)
    except (ValueError, OSError) as error:
        print(f"bench_expert: {error}", file=sys.stderr)
        return 1
    print("\n".join(lines))
    if illegal:
        print(f"bench_expert: {illegal} plan(s) broke the world rules", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark dcc_core.world.mapf.MAPFWorld against a straightforward per-agent-loop reference.

``ReferenceWorld`` below is a plain transliteration of the authors' environment (Python loops over
agents and cells, numpy used only for storage): it is the baseline measured in the same run, and
``tests/test_world.py`` checks that it agrees with ``MAPFWorld`` step by step.

Usage: .venv/bin/python scripts/bench_world.py [--agents 4 16 64 128] [--sizes 40 80] [--runs 5]
Reports, per setting, the median over runs of: steps/s, time per step, time per full observe() (all
agents) and per agent, and instance set-up time, for both implementations, with the speed-up.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dcc_core.data.instances import random_instance
from dcc_core.world.grid import ACTIONS, FOV_RADIUS, STAY
from dcc_core.world.mapf import MAPFWorld, Rewards

_UNREACHABLE = 2**31 - 1


class ReferenceWorld:
    """The authors' rules as plain loops: BFS per goal, cell-by-cell heuristic, agent-by-agent step."""

    def __init__(self, grid: np.ndarray, starts: np.ndarray, goals: np.ndarray) -> None:
        self.map = np.array(grid, dtype=np.int64)
        self.size = self.map.shape
        self.num_agents = len(starts)
        self.agents_pos = np.array(starts, dtype=np.int64)
        self.goals_pos = np.array(goals, dtype=np.int64)
        self.rewards = Rewards()
        rows, cols = self.size
        dist_map = np.full((self.num_agents, rows, cols), _UNREACHABLE, dtype=np.int64)
        for i in range(self.num_agents):
            gx, gy = int(self.goals_pos[i, 0]), int(self.goals_pos[i, 1])
            dist_map[i, gx, gy] = 0
            queue = deque([(gx, gy)])
            while queue:
                x, y = queue.popleft()
                for dx, dy in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                    nx, ny = x + dx, y + dy
                    if 0 <= nx < rows and 0 <= ny < cols and self.map[nx, ny] == 0:
                        if dist_map[i, nx, ny] > dist_map[i, x, y] + 1:
                            dist_map[i, nx, ny] = dist_map[i, x, y] + 1
                            queue.append((nx, ny))
        heuristic = np.zeros((self.num_agents, 4, rows, cols), dtype=bool)
        for x in range(rows):
            for y in range(cols):
                if self.map[x, y] == 0:
                    for i in range(self.num_agents):
                        d = dist_map[i, x, y]
                        if x > 0 and dist_map[i, x - 1, y] < d:
                            heuristic[i, 0, x, y] = True
                        if x < rows - 1 and dist_map[i, x + 1, y] < d:
                            heuristic[i, 1, x, y] = True
                        if y > 0 and dist_map[i, x, y - 1] < d:
                            heuristic[i, 2, x, y] = True
                        if y < cols - 1 and dist_map[i, x, y + 1] < d:
                            heuristic[i, 3, x, y] = True
        r = FOV_RADIUS
        self.heuristic = np.pad(heuristic, ((0, 0), (0, 0), (r, r), (r, r)))
        self.obstacles = np.pad(self.map, r).astype(bool)
        self.last_actions = np.zeros((self.num_agents, 5), dtype=bool)

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        r = FOV_RADIUS
        side = 2 * r + 1
        obs = np.zeros((self.num_agents, 6, side, side), dtype=bool)
        agent_map = np.zeros(self.size, dtype=bool)
        agent_map[self.agents_pos[:, 0], self.agents_pos[:, 1]] = True
        agent_map = np.pad(agent_map, r)
        for i, (x, y) in enumerate(self.agents_pos):
            obs[i, 0] = agent_map[x : x + side, y : y + side]
            obs[i, 0, r, r] = False
            obs[i, 1] = self.obstacles[x : x + side, y : y + side]
            obs[i, 2:] = self.heuristic[i, :, x : x + side, y : y + side]
        return obs, self.last_actions.astype(np.float32)

    def step(self, actions: list[int]) -> tuple[list[float], bool, list[bool]]:
        """One step with the reference's order of checks; returns (rewards, done, collided)."""
        table = self.rewards
        checking = list(range(self.num_agents))
        rewards: list[float] = []
        collided = [False] * self.num_agents
        next_pos = np.copy(self.agents_pos)
        for i in checking.copy():
            if actions[i] == STAY:
                checking.remove(i)
                on_goal = np.array_equal(self.agents_pos[i], self.goals_pos[i])
                rewards.append(table.stay_on_goal if on_goal else table.stay_off_goal)
            else:
                next_pos[i] += ACTIONS[actions[i]]
                rewards.append(table.move)

        def undo(i: int) -> None:
            next_pos[i] = self.agents_pos[i]
            rewards[i] = table.collision
            collided[i] = True

        for i in checking.copy():
            x, y = next_pos[i]
            if x < 0 or y < 0 or x >= self.size[0] or y >= self.size[1] or self.map[x, y] == 1:
                undo(i)
                checking.remove(i)
        conflict = True
        while conflict:
            conflict = False
            for i in checking:
                target = np.flatnonzero(np.all(next_pos[i] == self.agents_pos, axis=1))
                if len(target) and np.array_equal(next_pos[target[0]], self.agents_pos[i]):
                    j = int(target[0])
                    undo(i)
                    undo(j)
                    checking.remove(i)
                    checking.remove(j)
                    conflict = True
                    break
        conflict = True
        while conflict:
            conflict = False
            for i in checking:
                sharing = np.flatnonzero(np.all(next_pos == next_pos[i], axis=1)).tolist()
                if len(sharing) > 1:
                    movers = [j for j in sharing if j in checking]
                    if len(movers) == len(sharing):
                        movers.remove(min(movers))  # lowest index keeps the cell
                    for j in movers:
                        undo(j)
                        checking.remove(j)
                    conflict = True
                    break
        self.agents_pos = np.copy(next_pos)
        done = bool(np.array_equal(self.agents_pos, self.goals_pos))
        if done:
            rewards = [table.finish] * self.num_agents
        self.last_actions = np.zeros((self.num_agents, 5), dtype=bool)
        self.last_actions[np.arange(self.num_agents), np.array(actions)] = True
        return rewards, done, collided


@dataclass(frozen=True)
class Timing:
    setup_ms: float
    step_us: float
    observe_us: float


def _median_time(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of one call, in seconds."""
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def measure(world_cls: type, grid: np.ndarray, starts: np.ndarray, goals: np.ndarray,
            action_seq: np.ndarray, setup_repeats: int, observe_repeats: int) -> Timing:
    setup_s = _median_time(lambda: world_cls(grid, starts, goals), setup_repeats)
    world = world_cls(grid, starts, goals)
    step_samples = []
    for actions in action_seq:
        start = time.perf_counter()
        world.step(actions)
        step_samples.append(time.perf_counter() - start)
    observe_s = _median_time(world.observe, observe_repeats)
    return Timing(setup_s * 1e3, statistics.median(step_samples) * 1e6, observe_s * 1e6)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[4, 16, 64, 128])
    parser.add_argument("--sizes", type=int, nargs="+", default=[40, 80])
    parser.add_argument("--runs", type=int, default=5, help="instances per setting (median over them)")
    parser.add_argument("--steps", type=int, default=50, help="random-action steps timed per instance")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)

    header = ("| map | agents | impl | set-up ms | step us | steps/s | observe us (all) | observe us/agent |")
    print(header)
    print("|---|---|---|---|---|---|---|---|")
    for size in args.sizes:
        for num_agents in args.agents:
            per_impl: dict[str, list[Timing]] = {"reference": [], "MAPFWorld": []}
            for _ in range(args.runs):
                grid, starts, goals = random_instance(rng, size, num_agents, density=0.3)
                # Mostly moves, as under a trained policy; both implementations see the same actions.
                action_seq = rng.choice(5, size=(args.steps, num_agents), p=[0.225] * 4 + [0.1])
                per_impl["reference"].append(measure(ReferenceWorld, grid, starts, goals, action_seq, 1, 20))
                per_impl["MAPFWorld"].append(measure(MAPFWorld, grid, starts, goals, action_seq, 5, 200))
            medians = {}
            for name, timings in per_impl.items():
                setup = statistics.median(t.setup_ms for t in timings)
                step = statistics.median(t.step_us for t in timings)
                observe = statistics.median(t.observe_us for t in timings)
                medians[name] = (setup, step, observe)
                print(f"| {size}x{size} | {num_agents} | {name} | {setup:.2f} | {step:.1f} "
                      f"| {1e6 / step:,.0f} | {observe:.1f} | {observe / num_agents:.2f} |")
            ref, new = medians["reference"], medians["MAPFWorld"]
            print(f"| {size}x{size} | {num_agents} | speed-up | {ref[0] / new[0]:.1f}x "
                  f"| {ref[1] / new[1]:.1f}x | | {ref[2] / new[2]:.1f}x | |")
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

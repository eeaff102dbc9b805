"""Planning teacher: the expert's plan from any configuration, as labels for the next steps.

One-step PIBT labels rest on priorities built from a history no agent observes, so near-identical local
states get opposite labels. A plan does not: from the learner's own configuration LaCAM (``expert.solve``,
time-limited) finds a joint plan to the goals, and its next ``horizon`` steps label every agent. When no plan
comes in time, a PIBT rollout of ``horizon`` steps from the same configuration labels them instead.

``PlanningTeacher`` is called with the positions at every step of one rollout, in order. While the rollout
follows the plan it hands out the plan's actions (no search); when the rollout has left the plan it replans,
at most every ``relabel_every`` steps (DAgger every K steps, as MAPF-GPT's fine-tuning does), and labels the
steps in between as unknown (-1). Every plan records its makespan from the step it was made (``makespans``),
the signal that delta data generation (MAPF-GPT-DDG) uses to find the window where a rollout went wrong.
"""

from __future__ import annotations

import random
import time
from dataclasses import dataclass, field

import numpy as np

from dcc_core.planning.expert import (
    PIBT,
    initial_priorities,
    labeling_instance,
    next_priorities,
    plan_actions,
    priority_order,
    solve,
)

__all__ = ["PlanningTeacher", "TeacherConfig", "plan_labels"]


@dataclass
class TeacherConfig:
    horizon: int = 8  # expert steps labelled from one plan
    relabel_every: int = 8  # off the plan, replan at most this often (steps in between: no label)
    time_limit_s: float = 0.5  # LaCAM's budget per call; then a PIBT rollout
    max_plan_steps: int = 512  # longest plan LaCAM may return (the makespan it can measure)


def _pibt_rollout(grid: np.ndarray, positions: np.ndarray, goals: np.ndarray, dist: np.ndarray | None,
                  steps: int, seed: int) -> np.ndarray:
    """``steps`` steps of PIBT (swap technique, priorities from this configuration): (steps+1, n, 2)."""
    inst = labeling_instance(grid, goals, dist)
    pibt = PIBT(inst, random.Random(seed))
    config = inst.flat(positions)
    priorities = initial_priorities(inst, config)
    plan = [config]
    for _ in range(steps):
        config = pibt.step(config, priority_order(priorities))
        assert config is not None  # without constraints PIBT always yields a configuration
        priorities = next_priorities(priorities, config, inst.goals)
        plan.append(config)
    return inst.cells(plan)


def plan_labels(grid: np.ndarray, positions: np.ndarray, goals: np.ndarray, horizon: int,
                time_limit_s: float, dist: np.ndarray | None = None, seed: int = 0,
                max_plan_steps: int = 512) -> tuple[np.ndarray, np.ndarray, int | None]:
    """The expert's next ``horizon`` steps from ``positions``: (actions (H, n), configurations (H+1, n, 2),
    makespan of LaCAM's plan or None when it fell back to PIBT). Agents that arrive early stay on their goals."""
    plan = solve(grid, positions, goals, max_steps=max_plan_steps, time_limit_s=time_limit_s)
    makespan = None if plan is None else len(plan) - 1
    if plan is None:
        plan = _pibt_rollout(grid, positions, goals, dist, horizon, seed)
    if len(plan) < horizon + 1:  # solved sooner: everyone waits on the goal
        plan = np.concatenate([plan, np.repeat(plan[-1:], horizon + 1 - len(plan), axis=0)])
    plan = plan[: horizon + 1]
    return plan_actions(plan), plan, makespan


@dataclass
class PlanningTeacher:
    """Labels along one rollout of one instance (see the module docstring)."""

    grid: np.ndarray
    goals: np.ndarray
    dist: np.ndarray | None = None
    config: TeacherConfig = field(default_factory=TeacherConfig)
    seed: int = 0
    calls: int = 0  # plans made (LaCAM or its fallback)
    fallbacks: int = 0  # plans that fell back to PIBT
    search_s: float = 0.0  # time spent planning
    makespans: list[tuple[int, int | None]] = field(default_factory=list)  # (step, makespan) of each plan
    replanned: bool = False  # whether the last call made a new plan
    _t: int = 0
    _since_plan: int = 0
    _actions: np.ndarray | None = None
    _configs: np.ndarray | None = None
    _offset: int = 0

    def _on_plan(self, positions: np.ndarray) -> bool:
        return (self._configs is not None and self._offset < len(self._actions)
                and np.array_equal(self._configs[self._offset], positions))

    def __call__(self, positions: np.ndarray) -> np.ndarray:
        """Labels (n,) int64 for this step: the plan's actions, or -1 where the teacher does not label."""
        positions = np.asarray(positions, dtype=np.int64)
        self.replanned = False
        if not self._on_plan(positions):
            if self._configs is not None and self._since_plan < self.config.relabel_every:
                self._advance()
                return np.full(len(positions), -1, np.int64)
            self._replan(positions)
        labels = self._actions[self._offset].copy()
        self._offset += 1
        self._advance()
        return labels

    def _advance(self) -> None:
        self._t += 1
        self._since_plan += 1

    def _replan(self, positions: np.ndarray) -> None:
        c = self.config
        started = time.perf_counter()
        self._actions, self._configs, makespan = plan_labels(
            self.grid, positions, self.goals, c.horizon, c.time_limit_s, self.dist,
            seed=self.seed + self.calls, max_plan_steps=c.max_plan_steps)
        self.search_s += time.perf_counter() - started
        self.calls += 1
        self.fallbacks += makespan is None
        self.makespans.append((self._t, makespan))
        self._offset = 0
        self._since_plan = 0
        self.replanned = True

    def worst_window(self, min_rise: int = 3) -> int | None:
        """DDG's window choice: the step of the plan after which the predicted finish time (step + makespan)
        rose most between consecutive plans, if it rose by more than ``min_rise``; else None."""
        finish = [(t, t + m) for t, m in self.makespans if m is not None]
        best, best_rise = None, min_rise
        for (t0, f0), (_, f1) in zip(finish, finish[1:], strict=False):
            if f1 - f0 > best_rise:
                best, best_rise = t0, f1 - f0
        return best

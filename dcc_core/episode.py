"""One episode step, for every runner: ``dcc-eval``'s rollout and the ROS simulator node call the same code.

A step is: the world's observation -> the agents' actions (the runner's business: one process, or one per agent
over topics) -> the shield -> the world's rules. :class:`Episode` holds the world and the shield of one
episode; :meth:`Episode.step` does the last two parts and returns what the trace, the audit and the counters
need, so that "the swarm's trace equals dcc-eval's" holds by construction, not only by test.

Where a shield ran, ``proposed`` keeps the agents' own actions and ``actions`` the executed ones. With the
distributed shield over topics the agents have already agreed: the runner passes both and the step only
applies them; in one process (``dcc-eval --shield distributed``) the step runs the agents' rounds itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dcc_core.data.trace import TraceStep
from dcc_core.planning.shield import ShieldConfig
from dcc_core.world.grid import ACTIONS
from dcc_core.world.mapf import MAPFWorld, TaskSource


@dataclass(frozen=True)
class StepOutcome:
    t: int  # the step just executed
    positions: np.ndarray  # (n, 2) before the step
    actions: np.ndarray  # (n,) executed
    proposed: np.ndarray | None  # (n,) the agents' own actions where a shield ran, else None
    rewards: np.ndarray  # (n,)
    requests: list[tuple[int, int]]  # (requester, requested), sorted
    collided: np.ndarray  # (n,) moves the world's rules undid
    done: bool  # every agent on its goal after the step
    reached: np.ndarray | None = None  # lifelong: (n,) agents that reached their goal (and have their next one)

    @property
    def trace_step(self) -> TraceStep:
        return (self.t, self.positions, self.actions, self.rewards, self.requests, self.proposed)


@dataclass
class Conflicts:
    """Executed moves a shield agreed on but the world's rules had to undo: none may happen; kept for the audit."""

    count: int = 0
    log: list[dict] = field(default_factory=list)  # the first ``MAX_LOGGED``: {step, agents, cells}

    MAX_LOGGED = 100

    def add(self, step: int, positions: np.ndarray, actions: np.ndarray, collided: np.ndarray) -> dict:
        agents = np.flatnonzero(collided).tolist()
        entry = {"step": step, "agents": agents, "cells": (positions + ACTIONS[actions])[agents].tolist()}
        self.count += len(agents)
        if len(self.log) < self.MAX_LOGGED:
            self.log.append(entry)
        return entry


class Episode:
    """One episode's world and shield; :meth:`step` until :attr:`over`."""

    def __init__(self, grid: np.ndarray, starts: np.ndarray, goals: np.ndarray, max_steps: int | None = None,
                 shield: ShieldConfig | None = None, tasks: TaskSource | None = None) -> None:
        # ``tasks``: lifelong MAPF, a new goal on arrival (dcc_core.world.tasks); the episode runs max_steps steps.
        self.world = MAPFWorld(grid, starts, goals, max_steps, tasks=tasks)
        self.shield_config = shield if shield is not None and shield.name != "none" else None
        self.distributed = self.shield_config is not None and self.shield_config.name == "distributed"
        self.shield = (self.shield_config.make(self.world.grid, self.world.goals, self.world.goal_distances)
                       if self.shield_config is not None else None)
        self.conflicts = Conflicts()
        self.requests = 0

    @property
    def over(self) -> bool:
        return self.world.done or self.world.t >= self.world.max_steps

    @property
    def steps(self) -> int:
        """The episode's length as the paper counts it: the step limit for an unfinished one."""
        return self.world.t if self.world.done else self.world.max_steps

    def step(self, actions: np.ndarray, q_values: np.ndarray | None = None,
             requests: list[tuple[int, int]] | tuple = (), pinned: np.ndarray | None = None,
             proposed: np.ndarray | None = None) -> StepOutcome:
        """Shield ``actions`` (the agents' own; ``q_values`` their preferences) and apply them.

        ``pinned``: agents that sent no action; they stay and the shield may not push them.
        ``proposed``: given when the agents already agreed among themselves (the distributed shield over
        topics): ``actions`` are then the agreed moves, applied as they are.
        """
        world = self.world
        positions = world.positions  # step() replaces the array: these stay the "before" positions
        actions = np.asarray(actions, dtype=np.int64)
        shielded = proposed is not None
        if proposed is None and self.shield is not None:
            if q_values is None:
                raise ValueError("a shield needs a policy with Q values (the agents' preferences; a learned policy)")
            extra = {"fov": world.observe()[0]} if self.distributed else {}
            proposed, actions = actions, self.shield(positions, q_values, actions, pinned=pinned, **extra)
            shielded = True
        t = world.t
        result = world.step(actions)
        if shielded and result.collided.any():
            self.conflicts.add(t, positions, actions, result.collided)
        if result.reached is not None and result.reached.any() and self.shield is not None:
            self.shield.retarget(world.goals, world.goal_distances, result.reached)
        requests = sorted((int(i), int(j)) for i, j in requests)
        self.requests += len(requests)
        return StepOutcome(t, positions, actions, proposed, result.rewards, requests, result.collided, result.done,
                           result.reached)

    @property
    def shield_changes(self) -> int:
        return self.shield.changed if self.shield is not None else 0

    @property
    def shield_rescued_steps(self) -> int:
        return self.shield.rescued_steps if self.shield is not None else 0

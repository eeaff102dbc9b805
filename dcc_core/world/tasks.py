"""Task sources for lifelong MAPF: where an agent that reached its goal gets its next one.

- :class:`SeededTasks`: a free cell drawn at random (seeded) from the agent's connected component, never its
  current cell nor another agent's current goal (two agents never share a goal at one time);
- :class:`TaskList`: the goals of a JSON file, ``{"tasks": [[[x, y], ...], ...]}`` (one list per agent, taken in
  order after the instance's first goal and started again from its head once done).

Both are deterministic functions of the episode so far: every runner (``dcc-eval --lifelong``, the ROS
simulator) that steps the same world hands out the same goals.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy import ndimage

from dcc_core.world.mapf import MAPFWorld

TASK_SOURCES = ("seeded",)  # or a task file's path


class SeededTasks:
    """Random free cells of the agent's component, from one generator seeded by ``seed`` and the instance."""

    def __init__(self, seed: int = 0) -> None:
        self.seed = int(seed)

    def start(self, world: MAPFWorld) -> None:
        component, _ = ndimage.label(world.grid == 0)
        self._component = component
        self._cells = {int(c): np.argwhere(component == c) for c in np.unique(component[world.grid == 0])}
        # The instance is part of the seed, so two cases of one set get different task streams.
        entropy = [self.seed, *world.positions.ravel().tolist(), *world.goals.ravel().tolist()]
        self._rng = np.random.default_rng(entropy)

    def next_goal(self, world: MAPFWorld, agent: int, goals: np.ndarray) -> np.ndarray:
        x, y = world.positions[agent]
        cells = self._cells[int(self._component[x, y])]
        taken = {(int(a), int(b)) for a, b in goals}  # every current goal, the agent's own (= its cell) included
        if len(cells) <= len(taken & {(int(a), int(b)) for a, b in cells}):
            return goals[agent].copy()  # no other free cell: the agent keeps its goal
        while True:
            cell = cells[int(self._rng.integers(len(cells)))]
            if (int(cell[0]), int(cell[1])) not in taken:
                return cell.astype(np.int64)


class TaskList:
    """Each agent's goals in the order of a task file; bad entries refused in one line naming file, entry, value."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            data = json.loads(self.path.read_text())
        except json.JSONDecodeError as error:
            raise ValueError(f"{self.path}: not JSON ({error.msg} at line {error.lineno})") from None
        tasks = data.get("tasks") if isinstance(data, dict) else None
        if not isinstance(tasks, list) or not tasks:
            raise ValueError(f"{self.path}: expected {{\"tasks\": [[[x, y], ...], ...]}}, one goal list per agent")
        for i, goals in enumerate(tasks):
            if not isinstance(goals, list) or not goals:
                raise ValueError(f"{self.path}: tasks[{i}]: expected a non-empty list of [x, y] cells, got {goals!r}")
            for k, cell in enumerate(goals):
                if (not isinstance(cell, list) or len(cell) != 2
                        or not all(isinstance(v, int) and not isinstance(v, bool) for v in cell)):
                    raise ValueError(f"{self.path}: tasks[{i}][{k}]: expected [x, y] integers, got {cell!r}")
        self.tasks: list[list[list[int]]] = tasks

    def start(self, world: MAPFWorld) -> None:
        if len(self.tasks) < world.num_agents:
            raise ValueError(f"{self.path}: tasks: {len(self.tasks)} goal lists for {world.num_agents} agents")
        rows, cols = world.grid.shape
        component, _ = ndimage.label(world.grid == 0)
        for i in range(world.num_agents):
            home = component[tuple(world.positions[i])]
            for k, (x, y) in enumerate(self.tasks[i]):
                where = f"{self.path}: tasks[{i}][{k}]"
                if not (0 <= x < rows and 0 <= y < cols):
                    raise ValueError(f"{where}: goal {[x, y]} is off the {rows}x{cols} map")
                if world.grid[x, y] != 0:
                    raise ValueError(f"{where}: goal {[x, y]} is on an obstacle")
                if component[x, y] != home:
                    raise ValueError(f"{where}: goal {[x, y]} is unreachable from agent {i}'s start "
                                     f"{world.positions[i].tolist()}")
        self._next = [0] * world.num_agents

    def next_goal(self, world: MAPFWorld, agent: int, goals: np.ndarray) -> np.ndarray:
        seq = self.tasks[agent]
        k = self._next[agent] % len(seq)
        self._next[agent] += 1
        cell = np.array(seq[k], dtype=np.int64)
        others = np.delete(goals, agent, axis=0)
        if (others == cell).all(axis=1).any():
            j = int(np.flatnonzero((goals == cell).all(axis=1) & (np.arange(len(goals)) != agent))[0])
            raise ValueError(f"{self.path}: tasks[{agent}][{k}]: goal {cell.tolist()} is agent {j}'s current goal "
                             f"at step {world.t}")
        return cell


def task_source(spec: str | None, seed: int = 0) -> SeededTasks | TaskList:
    """``seeded`` (the default) or a task file's path."""
    if spec is None or spec == "seeded":
        return SeededTasks(seed)
    return TaskList(spec)

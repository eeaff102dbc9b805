"""The classical MAPF grid world of the authors' implementation (DHC/DCC), numpy-vectorized.

Rules (docs/reference.md, "Grid world"): all agents move at once; conflicts are resolved by
``resolve_moves`` in the order of the reference implementation; observations are (6, 9, 9) boolean
windows (other agents, obstacles, four DHC heuristic channels) with off-map cells 0 in every channel.

``resolve_moves`` and ``fov_neighbours`` are pure functions of positions and actions so that a ROS
simulator or a real-robot pose source can drive the same rules without a ``MAPFWorld``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy import ndimage

from dcc_core.world.grid import (
    ACTIONS,
    FOV_RADIUS,
    FOV_SIZE,
    NUM_ACTIONS,
    OBS_CHANNELS,
    STAY,
    UNREACHABLE,
    distance_maps,
)

# Observation channels are stored as bits of one uint8 per cell, so one gather serves all six channels.
_AGENT_BIT = np.uint8(1 << 0)
_OBSTACLE_BIT = np.uint8(1 << 1)
_HEURISTIC_SHIFT = 2  # channels 2..5 = up, down, left, right
_CHANNEL_SHIFTS = np.arange(OBS_CHANNELS, dtype=np.uint8).reshape(1, OBS_CHANNELS, 1, 1)

MAX_STEPS_SMALL = 256  # maps up to 40x40 (the paper's test setting)
MAX_STEPS_LARGE = 386  # larger maps (80x80 in the paper)


def default_max_steps(rows: int, cols: int | None = None) -> int:
    """Episode limit by map size: the paper's 256 steps up to 40x40 and 386 up to 80x80, measured by rows + cols
    (a path's Manhattan span), so 256 while rows + cols <= 80, 386 while <= 160, and beyond that 386 scaled by
    (rows + cols) / 160, rounded up (den520d's 256x257: 1238). ``cols`` defaults to ``rows`` (a square map)."""
    span = rows + (rows if cols is None else cols)
    if span <= 80:
        return MAX_STEPS_SMALL
    return MAX_STEPS_LARGE if span <= 160 else -(-MAX_STEPS_LARGE * span // 160)


def binary_grid(values: object, what: str = "map") -> np.ndarray:
    """``values`` as an int64 0/1 map: any integer, bool or real dtype is accepted when every value is exactly 0
    or 1 (the authors' published maps are mostly float32); otherwise ValueError naming the first other value."""
    array = np.asarray(values)
    if array.dtype.kind not in "biuf":
        raise ValueError(f"{what} must hold numbers 0 and 1, got dtype {array.dtype}")
    bad = ~((array == 0) | (array == 1))  # NaN is neither
    if bad.any():
        where = [int(i) for i in np.argwhere(bad)[0]]
        raise ValueError(f"{what} values must be 0 (free) or 1 (obstacle), got {array[tuple(where)].item()!r} "
                         f"at {where}")
    return array.astype(np.int64)


class TaskSource(Protocol):
    """Where a lifelong agent's next goal comes from (``dcc_core.world.tasks``)."""

    def start(self, world: MAPFWorld) -> None:
        """Called once the world is built (its grid, starts and first goals are set)."""

    def next_goal(self, world: MAPFWorld, agent: int, goals: np.ndarray) -> np.ndarray:
        """The next goal (2,) of ``agent``, which stands on its goal; ``goals``: every agent's current goal."""


@dataclass(frozen=True)
class Rewards:
    """Reward table of DHC/DCC. ``finish`` replaces every agent's reward on the finishing step."""

    move: float = -0.075
    stay_on_goal: float = 0.0
    stay_off_goal: float = -0.075
    collision: float = -0.5
    finish: float = 3.0


@dataclass(frozen=True)
class StepResult:
    rewards: np.ndarray  # float32 (n,)
    done: bool  # all agents stand on their goals after this step
    collided: np.ndarray  # bool (n,): the agent's move was undone
    reached: np.ndarray | None = None  # lifelong: bool (n,), the agent reached its goal (and has its next one)


def resolve_moves(
    grid: np.ndarray, positions: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Apply one simultaneous step of ``actions`` and resolve conflicts; pure function.

    Order (the reference implementation's): staying agents are fixed; moves off the map or into an
    obstacle are undone; movers that would swap cells are both undone; then, repeatedly, for every cell
    claimed by several agents: if an agent already fixed there (staying or undone) claims it, every
    mover claiming it is undone, otherwise the mover with the lowest index keeps it and the others are
    undone. Following into a vacated cell and rotation cycles of three or more are allowed.

    Returns ``(new_positions int64 (n, 2), collided bool (n,))``; ``collided`` marks undone moves.
    """
    positions = np.asarray(positions, dtype=np.int64)
    actions = np.asarray(actions, dtype=np.int64)
    num_agents = len(positions)
    if positions.shape != (num_agents, 2) or actions.shape != (num_agents,):
        raise ValueError(
            f"positions must be (n, 2) and actions (n,), got {positions.shape} and {actions.shape}"
        )
    # Seen as unsigned, negative actions are huge: one reduction checks both bounds.
    if num_agents and actions.view(np.uint64).max() >= NUM_ACTIONS:
        raise ValueError(f"actions must lie in 0..{NUM_ACTIONS - 1}, got {actions.tolist()}")
    rows, cols = grid.shape
    agent_ids = np.arange(num_agents)
    cell_index = np.array([cols, 1], dtype=np.int64)  # (x, y) -> x * cols + y

    moving = actions != STAY
    target = positions + ACTIONS[actions]
    inside = (target.view(np.uint64) < np.array(grid.shape, dtype=np.uint64)).all(axis=1)
    current_cell = positions @ cell_index
    # Off-map targets look up the agent's own (free) cell; ``inside`` rejects them anyway.
    target_cell = np.where(inside, target @ cell_index, current_cell)
    collided = moving & (~inside | (grid.ravel()[target_cell] != 0))
    moving &= ~collided

    # Swaps: the agent in my target cell moves into my cell. Undone agents stay put, so undoing a swap
    # never creates a new one and a single pass settles rule 3.
    occupant = np.full(rows * cols, -1, dtype=np.int64)
    occupant[current_cell] = agent_ids
    other = occupant[target_cell]
    other_safe = np.maximum(other, 0)
    swapping = moving & (other >= 0) & moving[other_safe] & (target_cell[other_safe] == current_cell)
    collided |= swapping
    moving &= ~swapping

    # Shared cells. Whether a cell ends up claimed by a fixed agent does not depend on the order cells
    # are settled in, so settling all shared cells at once per round matches the reference's one-by-one loop.
    next_cell = np.where(moving, target_cell, current_cell)
    while True:
        claims = np.bincount(next_cell, minlength=rows * cols)
        shared = moving & (claims[next_cell] > 1)
        if not shared.any():
            break
        fixed_claim = np.zeros(rows * cols, dtype=bool)
        fixed_claim[next_cell[~moving]] = True
        lowest_mover = np.full(rows * cols, num_agents, dtype=np.int64)
        np.minimum.at(lowest_mover, next_cell[moving], agent_ids[moving])
        undone = shared & (fixed_claim[next_cell] | (lowest_mover[next_cell] != agent_ids))
        collided |= undone
        moving &= ~undone
        next_cell[undone] = current_cell[undone]

    new_positions = np.where(moving[:, None], target, positions)
    return new_positions, collided


def fov_neighbours(positions: np.ndarray, radius: int = FOV_RADIUS) -> list[tuple[np.ndarray, np.ndarray]]:
    """For each agent i: (ids of j != i with max(|dx|, |dy|) <= radius, ascending; offsets pos_j - pos_i)."""
    positions = np.asarray(positions, dtype=np.int64)
    offsets = positions[None, :, :] - positions[:, None, :]  # offsets[i, j] = pos_j - pos_i
    in_view = np.abs(offsets).max(axis=2) <= radius
    np.fill_diagonal(in_view, False)
    result = []
    for i in range(len(positions)):
        ids = np.flatnonzero(in_view[i])
        result.append((ids, offsets[i, ids]))
    return result


def instance_problem(
    grid: np.ndarray, starts: np.ndarray, goals: np.ndarray, all_cells_distinct: bool
) -> str | None:
    """Describe what makes ``(grid, starts, goals)`` an invalid instance, or None if it is valid.

    ``all_cells_distinct`` also forbids a goal on another agent's start (the generator's guarantee).
    """
    if grid.ndim != 2 or grid.shape[0] == 0 or grid.shape[1] == 0:
        return f"map must be a non-empty 2-D array, got shape {grid.shape}"
    if not np.isin(grid, (0, 1)).all():
        return "map values must be 0 (free) or 1 (obstacle)"
    num_agents = len(starts)
    if starts.ndim != 2 or starts.shape[1:] != (2,) or num_agents == 0:
        return f"starts must have shape (n, 2) with n >= 1, got {starts.shape}"
    if goals.shape != starts.shape:
        return f"goals must have the shape of starts {starts.shape}, got {goals.shape}"
    for name, cells in (("start", starts), ("goal", goals)):
        off_map = (cells < 0).any(axis=1) | (cells[:, 0] >= grid.shape[0]) | (cells[:, 1] >= grid.shape[1])
        if off_map.any():
            i = int(np.flatnonzero(off_map)[0])
            return f"{name} of agent {i} {cells[i].tolist()} is off the {grid.shape[0]}x{grid.shape[1]} map"
        on_obstacle = grid[cells[:, 0], cells[:, 1]] != 0
        if on_obstacle.any():
            i = int(np.flatnonzero(on_obstacle)[0])
            return f"{name} of agent {i} {cells[i].tolist()} is on an obstacle"
    groups = [("starts", starts), ("goals", goals)]
    if all_cells_distinct:
        groups.append(("starts and goals", np.concatenate([starts, goals])))
    for name, cells in groups:
        unique, counts = np.unique(cells, axis=0, return_counts=True)
        if (counts > 1).any():
            return f"{name} share cell {unique[np.argmax(counts > 1)].tolist()}"
    # 4-connected components (ndimage.label's default structure) decide reachability in O(m^2).
    component, _ = ndimage.label(grid == 0)
    unreachable = component[starts[:, 0], starts[:, 1]] != component[goals[:, 0], goals[:, 1]]
    if unreachable.any():
        i = int(np.flatnonzero(unreachable)[0])
        return f"goal {goals[i].tolist()} of agent {i} is unreachable from its start {starts[i].tolist()}"
    return None


class MAPFWorld:
    """One MAPF episode: positions, goals, conflict resolution, rewards and observations.

    Everything static (BFS distances, heuristic channels, obstacle channel) is computed and padded once
    here, so ``observe`` is a single windowed gather.
    """

    def __init__(
        self,
        grid: np.ndarray,
        starts: np.ndarray,
        goals: np.ndarray,
        max_steps: int | None = None,
        rewards: Rewards | None = None,
        tasks: TaskSource | None = None,
    ) -> None:
        grid = binary_grid(grid)  # a cast alone would turn 0.5 into a free cell
        starts = np.asarray(starts, dtype=np.int64)
        goals = np.asarray(goals, dtype=np.int64)
        problem = instance_problem(grid, starts, goals, all_cells_distinct=False)
        if problem is not None:
            raise ValueError(f"invalid MAPF instance: {problem}")
        self.grid = grid
        self.goals = goals
        self.positions = starts.copy()
        self.max_steps = default_max_steps(*grid.shape) if max_steps is None else int(max_steps)
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.rewards = Rewards() if rewards is None else rewards
        self.num_agents = len(starts)
        self.last_actions = np.full(self.num_agents, -1, dtype=np.int64)
        self.t = 0
        # Lifelong MAPF: an agent on its goal gets its next one from ``tasks`` for the next step; never done.
        self.tasks = tasks
        self.goals_reached = np.zeros(self.num_agents, dtype=np.int64)  # per agent, lifelong
        self.reached_log: list[tuple[int, int, tuple[int, int]]] = []  # lifelong: (step, agent, goal reached)
        self._on_goal_before = np.zeros(self.num_agents, dtype=bool)  # lifelong: on the goal before the last step
        self.done = tasks is None and bool(self.on_goal().all())

        self.goal_distances = distance_maps(grid, goals)  # int32 (n, rows, cols)
        self._build_static_channels()
        if tasks is not None:
            tasks.start(self)

    def _packed_channels(self, dist: np.ndarray) -> np.ndarray:
        """Obstacle and heuristic bits per cell for the goals whose distance maps are ``dist`` (k, rows, cols)."""
        # Padding with UNREACHABLE makes off-map neighbours never "lower the distance".
        padded_dist = np.pad(dist, ((0, 0), (1, 1), (1, 1)), constant_values=UNREACHABLE)
        neighbour_dist = (
            padded_dist[:, :-2, 1:-1],  # up    (x - 1)
            padded_dist[:, 2:, 1:-1],  # down  (x + 1)
            padded_dist[:, 1:-1, :-2],  # left  (y - 1)
            padded_dist[:, 1:-1, 2:],  # right (y + 1)
        )
        free = self.grid == 0
        packed = np.where(free, np.uint8(0), _OBSTACLE_BIT)[None].repeat(len(dist), axis=0)
        for direction, nd in enumerate(neighbour_dist):
            lowers = (nd < dist) & free
            packed |= lowers.astype(np.uint8) << np.uint8(_HEURISTIC_SHIFT + direction)
        return packed

    def _build_static_channels(self) -> None:
        rows, cols = self.grid.shape
        packed = self._packed_channels(self.goal_distances)
        # Off-map cells are 0 in every channel (the obstacle channel included), hence zero padding.
        r = FOV_RADIUS
        self._static = np.pad(packed, ((0, 0), (r, r), (r, r)))
        self._static_windows = sliding_window_view(self._static, (FOV_SIZE, FOV_SIZE), axis=(1, 2))
        self._agent_layer = np.zeros((rows + 2 * r, cols + 2 * r), dtype=np.uint8)
        self._agent_windows = sliding_window_view(self._agent_layer, (FOV_SIZE, FOV_SIZE))
        self._agent_ids = np.arange(self.num_agents)

    def heuristic_channels(self) -> np.ndarray:
        """The four DHC heuristic channels on the whole map: bool (n, 4, rows, cols)."""
        r = FOV_RADIUS
        packed = self._static[:, r:-r, r:-r]
        shifts = np.arange(_HEURISTIC_SHIFT, _HEURISTIC_SHIFT + 4, dtype=np.uint8).reshape(1, 4, 1, 1)
        return ((packed[:, None] >> shifts) & 1).astype(bool)

    def on_goal(self) -> np.ndarray:
        return (self.positions == self.goals).all(axis=1)

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        """Return (obs bool (n, 6, 9, 9), previous action one-hot float32 (n, 5), zeros before step 1)."""
        r = FOV_RADIUS
        x, y = self.positions[:, 0], self.positions[:, 1]
        self._agent_layer.fill(0)
        self._agent_layer[x + r, y + r] = _AGENT_BIT
        window = self._static_windows[self._agent_ids, x, y] | self._agent_windows[x, y]
        window[:, r, r] &= ~_AGENT_BIT  # the agent itself is not an "other agent"
        # 0/1 uint8 reinterpreted as bool: no extra copy.
        obs = ((window[:, None] >> _CHANNEL_SHIFTS) & 1).view(bool)
        last_onehot = np.zeros((self.num_agents, NUM_ACTIONS), dtype=np.float32)
        acted = self.last_actions >= 0
        last_onehot[acted, self.last_actions[acted]] = 1.0
        return obs, last_onehot

    def fov_neighbours(self) -> list[tuple[np.ndarray, np.ndarray]]:
        return fov_neighbours(self.positions)

    def step(self, actions: np.ndarray) -> StepResult:
        if self.done:
            raise RuntimeError("step() called on a finished episode (all agents are on their goals)")
        actions = np.asarray(actions, dtype=np.int64)
        new_positions, collided = resolve_moves(self.grid, self.positions, actions)
        self._on_goal_before = self.on_goal()
        stays = actions == STAY
        table = self.rewards
        stay_reward = np.where(self.on_goal(), table.stay_on_goal, table.stay_off_goal)
        rewards = np.where(stays, stay_reward, table.move)
        rewards = np.where(collided, table.collision, rewards).astype(np.float32)
        self.positions = new_positions
        self.last_actions = actions.copy()
        self.t += 1
        if self.tasks is not None:
            return StepResult(rewards=rewards, done=False, collided=collided, reached=self._next_tasks())
        self.done = bool(self.on_goal().all())
        if self.done:
            rewards[:] = table.finish
        return StepResult(rewards=rewards, done=self.done, collided=collided)

    def _next_tasks(self) -> np.ndarray:
        """Lifelong: count the agents on their goals and hand each its next goal (seen from the next step on)."""
        assert self.tasks is not None
        # An arrival counts once: an agent the source left on its goal (no other free cell) is not counted again.
        reached = self.on_goal() & ~self._on_goal_before
        if not reached.any():
            return reached
        goals = self.goals.copy()
        for i in np.flatnonzero(reached).tolist():
            self.reached_log.append((self.t, i, (int(goals[i, 0]), int(goals[i, 1]))))
            goals[i] = self.tasks.next_goal(self, i, goals)
        self.goals_reached += reached
        self.set_goals(goals)
        return reached

    @property
    def throughput(self) -> float:
        """Lifelong: goals reached per step, all agents together."""
        return float(self.goals_reached.sum()) / max(self.t, 1)

    def set_goals(self, goals: np.ndarray) -> np.ndarray:
        """Give agents new goals (lifelong); distances and heuristic channels follow. Returns the changed mask."""
        goals = np.asarray(goals, dtype=np.int64)
        if goals.shape != self.goals.shape:
            raise ValueError(f"goals must have shape {self.goals.shape}, got {goals.shape}")
        problem = instance_problem(self.grid, self.positions, goals, all_cells_distinct=False)
        if problem is not None:
            raise ValueError(f"invalid goals: {problem.replace('start', 'position')}")
        changed = (goals != self.goals).any(axis=1)
        if changed.any():
            idx = np.flatnonzero(changed)
            self.goals = goals.copy()
            self.goal_distances[idx] = distance_maps(self.grid, goals[idx])
            r = FOV_RADIUS
            # In place: the sliding windows of ``observe`` are views of ``_static``.
            self._static[idx, r:-r, r:-r] = self._packed_channels(self.goal_distances[idx])
        return changed

    def set_positions(self, positions: np.ndarray) -> None:
        """Overwrite the positions (external pose source); they must be distinct free cells on the map."""
        positions = np.asarray(positions, dtype=np.int64)
        if positions.shape != self.positions.shape:
            raise ValueError(f"positions must have shape {self.positions.shape}, got {positions.shape}")
        problem = instance_problem(self.grid, positions, self.goals, all_cells_distinct=False)
        if problem is not None:
            raise ValueError(f"invalid positions: {problem.replace('start', 'position')}")
        self.positions = positions.copy()
        self.done = self.tasks is None and bool(self.on_goal().all())

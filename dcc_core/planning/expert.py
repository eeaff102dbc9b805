"""Centralized expert planner: LaCAM search over PIBT steps, and a one-step PIBT labeler.

Both follow Okumura's algorithms (PIBT, AIJ 2022; LaCAM, AAAI 2023) under this project's world rules
(docs/reference.md, "Grid world"): all agents move at once by one cell in the 4 directions or stay,
never onto an obstacle, never two agents in one cell, never two agents swapping cells; following an
agent into the cell it vacates and rotations of three or more agents are legal.

- ``solve`` runs LaCAM: a depth-first search over configurations whose successors come from PIBT under
  lazily added constraints, so it is complete (it finds a plan whenever one exists, given time, and
  proves small hopeless cases hopeless). Its first plan follows PIBT wherever PIBT makes progress, which
  keeps makespans near the lower bound; where PIBT would livelock the search leaves the PIBT trajectory.
  PIBT here has the swap technique of Okumura's LaCAM2/3 code, and each connected free component's
  agents are searched on their own.
- ``pibt_solve`` runs PIBT alone (plain by default: the baseline of ``scripts/bench_expert.py``).
- ``expert_actions`` is one PIBT step from any configuration (the stateless DAgger labeler);
  ``PIBTLabeler`` is the same step with PIBT's history, for labeling along a whole rollout.

Internally a cell is a flat index ``x * width + y``; a configuration is a list of flat cells, one per agent.
The building blocks are public for the planners built on them (``shield``, ``teacher`` beside it):
``checked_instance``, ``FlatInstance`` (and its cached ``labeling_instance``), the ``PIBT`` step, and PIBT's
priorities (``initial_priorities``, ``next_priorities``, ``priority_order``).
"""

from __future__ import annotations

import random
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from dcc_core.world.grid import ACTIONS, STAY, distance_maps
from dcc_core.world.mapf import default_max_steps, instance_problem

__all__ = [
    "PIBT",
    "FlatInstance",
    "PIBTLabeler",
    "SolverConfig",
    "checked_instance",
    "expert_actions",
    "initial_priorities",
    "labeling_instance",
    "next_priorities",
    "pibt_solve",
    "plan_actions",
    "priority_order",
    "solve",
]


@dataclass(frozen=True)
class SolverConfig:
    """Knobs of ``solve`` beyond the instance; the defaults are the measured reference setting."""

    # Seeds the PIBT tie-breaking and LaCAM's successor order; equal seeds give equal plans.
    seed: int = 0
    # A budget of search iterations per connected group, beside the time limit: unlike the clock it gives
    # the same answer on every machine (the shield's rescue plans need that for identical traces).
    max_iterations: int | None = None


# ----------------------------------------------------------------------------------------------
# Instance checks and the flat-index view shared by PIBT and LaCAM.


def checked_instance(grid: np.ndarray, positions: np.ndarray, goals: np.ndarray,
                     what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """int64 copies of a valid instance; ValueError naming the first problem otherwise."""
    grid = np.asarray(grid)
    positions = np.asarray(positions)
    goals = np.asarray(goals)
    for name, arr in (("grid", grid), (what + "s", positions), ("goals", goals)):
        if not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"{name} must hold integers, got dtype {arr.dtype}")
    grid, positions, goals = (a.astype(np.int64) for a in (grid, positions, goals))
    problem = instance_problem(grid, positions, goals, all_cells_distinct=False)
    if problem is not None:
        raise ValueError(f"invalid MAPF instance: {problem.replace('start', what)}")
    return grid, positions, goals


class FlatInstance:
    """Flat-index tables: free neighbours of each cell (with the cell itself last) and per-agent distances."""

    def __init__(self, grid: np.ndarray, goals: np.ndarray, dist: np.ndarray):
        m0, m1 = grid.shape
        self.width = m1
        self.num_cells = m0 * m1
        self.num_free = int((grid == 0).sum())
        free = np.pad(grid == 0, 1, constant_values=False)
        neighbours: list[list[int]] = [[] for _ in range(self.num_cells)]
        xs, ys = np.nonzero(grid == 0)
        # Free neighbours in action order (up, down, left, right); the stay move goes last.
        ok = np.stack([free[xs + 1 + dx, ys + 1 + dy] for dx, dy in ACTIONS[:STAY]], axis=1)
        step = [int(dx * m1 + dy) for dx, dy in ACTIONS[:STAY]]
        for v, row in zip((xs * m1 + ys).tolist(), ok.tolist(), strict=True):
            neighbours[v] = [v + s for s, good in zip(step, row, strict=True) if good] + [v]
        self.neighbours = neighbours
        self.goals: list[int] = (goals[:, 0] * m1 + goals[:, 1]).tolist()
        # Python lists: the planners read single entries in tight loops, where numpy scalars are slow.
        self.dist: list[list[int]] = dist.reshape(len(goals), -1).tolist()

    def flat(self, cells: np.ndarray) -> list[int]:
        return (cells[:, 0] * self.width + cells[:, 1]).tolist()

    def cells(self, configs: Sequence[Sequence[int]]) -> np.ndarray:
        flat = np.asarray(configs, dtype=np.int64)
        return np.stack([flat // self.width, flat % self.width], axis=-1)


# ----------------------------------------------------------------------------------------------
# PIBT: one step of all agents by priority inheritance.


class PIBT:
    """Configuration generator: the next configuration from ``config`` by PIBT, optionally with some
    agents' next cells fixed in advance (LaCAM's constraints)."""

    def __init__(self, inst: FlatInstance, rng: random.Random | None, swap: bool = True):
        self.inst = inst
        self.rng = rng
        self.swap = swap
        self.occupied_now = [-1] * inst.num_cells
        self.occupied_next = [-1] * inst.num_cells

    # The swap technique of Okumura's LaCAM2/LaCAM3 code: plain PIBT cannot make two agents in a
    # corridor pass each other. When the agent ahead must get behind us, we step back instead and pull
    # it along, until the pair reaches a cell where it can pass.

    def _is_dead_end_on_goal(self, u: int) -> bool:
        # A cell whose occupant never needs to move: a dead end holding an agent on its own goal.
        k = self.occupied_now[u]
        return k >= 0 and len(self.inst.neighbours[u]) == 2 and self.inst.goals[k] == u

    def _ways_on(self, at: int, came_from: int) -> tuple[int, int]:
        """(number of cells a pair can use from ``at`` besides ``came_from``, the last such cell)."""
        count, last = 0, -1
        for u in self.inst.neighbours[at][:-1]:
            if u != came_from and not self._is_dead_end_on_goal(u):
                count += 1
                last = u
        return count, last

    def _swap_required(self, pusher: int, puller: int, at_pusher: int, at_puller: int) -> bool:
        d_push, d_pull = self.inst.dist[pusher], self.inst.dist[puller]
        while d_push[at_puller] < d_push[at_pusher]:
            count, ahead = self._ways_on(at_puller, at_pusher)
            if count >= 2:
                return False  # they can pass each other here without the technique
            if count == 0:
                break
            at_pusher, at_puller = at_puller, ahead
        return d_pull[at_pusher] < d_pull[at_puller] and (
            d_push[at_pusher] == 0 or d_push[at_puller] < d_push[at_pusher])

    def _swap_possible(self, at_pusher: int, at_puller: int) -> bool:
        origin = at_pusher
        for _ in range(self.inst.num_cells):  # a walk along a corridor; bounded to be safe
            if at_puller == origin:
                return False
            count, ahead = self._ways_on(at_puller, at_pusher)
            if count >= 2:
                return True  # a branching cell where the pair can pass
            if count == 0:
                return False  # dead end
            at_pusher, at_puller = at_puller, ahead
        return False

    def _swap_partner(self, i: int, best: int, config: list[int], nxt: list[int]) -> int:
        """The agent to pull behind us instead of pushing, or -1."""
        occ_now, v = self.occupied_now, config[i]
        j = occ_now[best]
        if j >= 0 and j != i and nxt[j] < 0 and self._swap_required(i, j, v, best) \
                and self._swap_possible(best, v):
            return j
        if best != v:
            # Clearing: an agent behind us would have to swap with us one step later.
            for u in self.inst.neighbours[v][:-1]:
                k = occ_now[u]
                if k >= 0 and best != u and self._swap_required(k, i, v, best) \
                        and self._swap_possible(best, v):
                    return k
        return -1

    def step(
        self,
        config: list[int],
        order: Sequence[int],
        constraints: Sequence[tuple[int, int]] = (),
        prefs: Sequence[Sequence[int] | None] | None = None,
    ) -> list[int] | None:
        """Next configuration, or None when the constraints or a top-priority agent cannot be satisfied.

        ``prefs[i]``, when given and not None, is agent i's own candidate order (its next cells, best first,
        each a cell of ``inst.neighbours``); such an agent tries exactly those and gets no swap technique.
        Agents without one use PIBT's distance order."""
        neighbours, dists = self.inst.neighbours, self.inst.dist
        occ_now, occ_next = self.occupied_now, self.occupied_next
        tie = self.rng.random if self.rng is not None else None
        nxt = [-1] * len(config)
        reserved: list[int] = []  # every cell written in occ_next, to reset it afterwards

        def push(i: int) -> bool:
            v = config[i]
            d = dists[i]
            given = prefs[i] if prefs is not None else None
            if given is not None:
                cands = list(given)
                partner = -1
            else:
                # Closest to goal first; among equals prefer a vacant cell (no one to push), then chance.
                if tie is None:
                    cands = sorted(neighbours[v], key=lambda u: d[u] + 0.5 * (occ_now[u] >= 0))
                else:
                    cands = sorted(neighbours[v], key=lambda u: d[u] + 0.5 * (occ_now[u] >= 0) + 0.4 * tie())
                partner = self._swap_partner(i, cands[0], config, nxt) if self.swap else -1
            if partner >= 0:
                cands.reverse()  # step away from the goal so the partner can follow
            for rank, u in enumerate(cands):
                if occ_next[u] >= 0:
                    continue  # vertex conflict
                k = occ_now[u]
                if k >= 0 and nxt[k] == v:
                    continue  # swap with an agent that already moves into our cell
                occ_next[u] = i
                reserved.append(u)
                nxt[i] = u
                if k >= 0 and k != i and nxt[k] < 0 and not push(k):
                    continue  # the occupant could not leave: try our next candidate
                if rank == 0 and partner >= 0 and nxt[partner] < 0 and occ_next[v] < 0:
                    occ_next[v] = partner  # pull the partner into the cell we leave
                    reserved.append(v)
                    nxt[partner] = v
                return True
            # Nowhere to go: stay (this may take back a cell reserved for us by a failed parent).
            occ_next[v] = i
            reserved.append(v)
            nxt[i] = v
            return False

        for i, v in enumerate(config):
            occ_now[v] = i
        try:
            for i, u in constraints:
                if occ_next[u] >= 0:
                    return None  # two constrained agents on one cell
                k = occ_now[u]
                if k >= 0 and nxt[k] == config[i]:
                    return None  # two constrained agents swapping
                occ_next[u] = i
                reserved.append(u)
                nxt[i] = u
            for i in order:
                if nxt[i] < 0 and not push(i):
                    return None
            return nxt
        finally:
            for v in config:
                occ_now[v] = -1
            for u in reserved:
                occ_next[u] = -1


def initial_priorities(inst: FlatInstance, config: list[int]) -> list[float]:
    """PIBT's priorities without history: dist / free cells, in [0, 1), so the farthest agent goes first."""
    return [inst.dist[i][v] / max(inst.num_free, 1) for i, v in enumerate(config)]


def priority_order(priorities: Sequence[float]) -> list[int]:
    """The agents, highest priority first; a stable sort, so among equal priorities the lower index goes first."""
    return sorted(range(len(priorities)), key=lambda i: -priorities[i])


def next_priorities(priorities: Sequence[float], config: list[int], goals: list[int]) -> list[float]:
    """PIBT's rule: +1 per step away from the goal, back to the initial fraction once on it."""
    return [p - int(p) if v == g else p + 1.0 for p, v, g in zip(priorities, config, goals, strict=True)]


# ----------------------------------------------------------------------------------------------
# LaCAM: complete search over configurations with PIBT as the successor generator.


@dataclass
class _LowNode:
    """A constraint-tree node: agents ``who`` must move to cells ``where`` (in the high node's order)."""

    who: tuple[int, ...] = ()
    where: tuple[int, ...] = ()


@dataclass
class _HighNode:
    config: list[int]
    parent: _HighNode | None
    depth: int  # steps from the start along parent links
    priorities: list[float]
    order: list[int]
    tree: deque[_LowNode] = field(default_factory=lambda: deque([_LowNode()]))


def _lacam(inst: FlatInstance, starts: list[int], rng: random.Random, deadline: float,
           max_steps: int, max_iterations: int | None = None) -> list[list[int]] | None:
    """LaCAM's depth-first search; the plan (list of configurations) or None (none within
    ``max_steps`` found before ``deadline`` and within ``max_iterations``, or the search space is exhausted)."""
    goals = inst.goals
    n = len(starts)
    pibt = PIBT(inst, rng)
    prio = initial_priorities(inst, starts)
    root = _HighNode(starts, None, 0, prio, priority_order(prio))
    if starts == goals:
        return [starts]
    open_stack = [root]
    explored: dict[tuple[int, ...], _HighNode] = {tuple(starts): root}
    goal_key = tuple(goals)
    iterations = 0
    while open_stack:
        iterations += 1
        if iterations % 32 == 0 and time.perf_counter() > deadline:
            return None
        if max_iterations is not None and iterations > max_iterations:
            return None
        high = open_stack[-1]
        if not high.tree or high.depth >= max_steps:
            open_stack.pop()
            continue
        low = high.tree.popleft()
        depth = len(low.who)
        if depth < n:
            # Lazily branch on the next agent's possible moves (LaCAM's constraint tree).
            i = high.order[depth]
            moves = list(inst.neighbours[high.config[i]])
            rng.shuffle(moves)
            for u in moves:
                high.tree.append(_LowNode(low.who + (i,), low.where + (u,)))
        nxt = pibt.step(high.config, high.order, tuple(zip(low.who, low.where, strict=True)))
        if nxt is None:
            continue
        key = tuple(nxt)
        seen = explored.get(key)
        if seen is not None:
            open_stack.append(seen)  # known configuration: resume the search there (LaCAM)
            continue
        prio = next_priorities(high.priorities, nxt, goals)
        node = _HighNode(nxt, high, high.depth + 1, prio, priority_order(prio))
        if key == goal_key:
            plan: list[list[int]] = []
            walk: _HighNode | None = node
            while walk is not None:
                plan.append(walk.config)
                walk = walk.parent
            return plan[::-1]
        explored[key] = node
        open_stack.append(node)
    return None


# ----------------------------------------------------------------------------------------------
# Public API.


def solve(
    grid: np.ndarray,
    starts: np.ndarray,
    goals: np.ndarray,
    max_steps: int = 256,
    time_limit_s: float = 10.0,
    config: SolverConfig | None = None,
) -> np.ndarray | None:
    """Plan all agents from ``starts`` to ``goals`` with LaCAM (PIBT successors with the swap technique).

    Returns int64 configurations of shape (T+1, n, 2): row 0 is ``starts``, row T the first configuration
    with every agent on its goal, each step legal under the world rules, T <= ``max_steps``. Returns None
    when no such plan exists or none was found within ``time_limit_s`` seconds.
    Raises ValueError on a malformed instance (a cell off the map or on an obstacle, two agents on one
    cell, a goal outside its start's connected component).
    """
    config = config or SolverConfig()
    deadline = time.perf_counter() + time_limit_s
    if max_steps < 0:
        raise ValueError(f"max_steps must be >= 0, got {max_steps}")
    grid, starts, goals = checked_instance(grid, starts, goals, "start")
    dist = distance_maps(grid, goals)
    # Agents in different connected components never meet: search each group on its own, which keeps
    # LaCAM's configuration space small and proves a hopeless group hopeless quickly.
    labels, _ = ndimage.label(grid == 0)
    group_of = labels[starts[:, 0], starts[:, 1]]
    plan = starts[None].copy()
    for label in np.unique(group_of):
        members = np.flatnonzero(group_of == label)
        inst = FlatInstance(grid, goals[members], dist[members])
        rng = random.Random(config.seed)
        part = _lacam(inst, inst.flat(starts[members]), rng, deadline, max_steps, config.max_iterations)
        if part is None:
            return None
        cells = inst.cells(part)
        if len(cells) > len(plan):  # groups that finish sooner wait on their goals
            plan = np.concatenate([plan, np.repeat(plan[-1:], len(cells) - len(plan), axis=0)])
        plan[: len(cells), members] = cells
        plan[len(cells):, members] = cells[-1]
    return plan


def pibt_solve(
    grid: np.ndarray,
    starts: np.ndarray,
    goals: np.ndarray,
    max_steps: int = 256,
    time_limit_s: float = 10.0,
    seed: int | None = 0,
    swap: bool = False,
) -> np.ndarray | None:
    """Plain PIBT (Okumura et al., AIJ 2022) from ``starts`` until every agent stands on its goal: the
    same return as ``solve``, None when that takes more than ``max_steps`` steps or ``time_limit_s``.
    ``seed=None`` breaks ties without chance; ``swap=True`` adds the swap technique."""
    deadline = time.perf_counter() + time_limit_s
    grid, starts, goals = checked_instance(grid, starts, goals, "start")
    inst = FlatInstance(grid, goals, distance_maps(grid, goals))
    pibt = PIBT(inst, random.Random(seed) if seed is not None else None, swap)
    config = inst.flat(starts)
    priorities = initial_priorities(inst, config)
    plan = [config]
    while config != inst.goals:
        if len(plan) > max_steps or time.perf_counter() > deadline:
            return None
        config = pibt.step(config, priority_order(priorities))
        assert config is not None  # without constraints PIBT always yields a configuration
        priorities = next_priorities(priorities, config, inst.goals)
        plan.append(config)
    return inst.cells(plan)


def labeling_instance(grid: np.ndarray, goals: np.ndarray, dist: np.ndarray | None) -> FlatInstance:
    """The flat tables of (grid, goals), cached: a labeler is called at every step of a rollout on the
    same map and goals, and building the tables costs ~20x one PIBT step. ``dist`` must be
    ``distance_maps(grid, goals)`` (it only saves the BFS on a cache miss)."""
    if dist is not None and np.shape(dist) != (len(goals), *grid.shape):
        want = (len(goals), *grid.shape)
        raise ValueError(f"dist must have shape {want} (distance_maps(grid, goals)), got {np.shape(dist)}")
    key = (grid.shape, grid.tobytes(), goals.tobytes())
    inst = _LABELING_CACHE.pop(key, None)
    if inst is None:
        inst = FlatInstance(grid, goals, distance_maps(grid, goals) if dist is None else np.asarray(dist))
        if len(_LABELING_CACHE) >= _LABELING_CACHE_SIZE:
            _LABELING_CACHE.pop(next(iter(_LABELING_CACHE)))  # least recently used
    _LABELING_CACHE[key] = inst
    return inst


_LABELING_CACHE: dict[tuple, FlatInstance] = {}
_LABELING_CACHE_SIZE = 32


def _pibt_actions(inst: FlatInstance, positions: np.ndarray, priorities: list[float],
                  rng: random.Random | None) -> np.ndarray:
    config = inst.flat(positions)
    nxt = PIBT(inst, rng).step(config, priority_order(priorities))
    assert nxt is not None  # without constraints PIBT always yields a configuration
    return plan_actions(inst.cells([config, nxt]))[0]


def expert_actions(
    grid: np.ndarray,
    positions: np.ndarray,
    goals: np.ndarray,
    dist: np.ndarray | None = None,
    priorities: np.ndarray | None = None,
    seed: int | None = None,
) -> np.ndarray:
    """One PIBT step (with the swap technique) from any configuration: int64 actions (n,) in
    ``dcc_core.world.grid.ACTIONS`` order. This is the stateless DAgger labeler; ``PIBTLabeler`` is the same
    step with PIBT's history, which labels far better along a whole rollout.

    Priorities without history (``priorities=None``): ``dist(position, goal) / number of free cells``,
    i.e. agents farther from their goal decide first, agents on their goal last, ties to the lower agent
    index. A caller may pass PIBT's running priorities instead (higher decides first). Ties between
    equally near cells go to a vacant cell, then, with ``seed=None``, to the first in action order
    (equal input, equal output), else by chance from ``seed``. The actions move no two agents into one
    cell and swap no pair, so the world applies all of them without a collision.
    ``dist`` = ``distance_maps(grid, goals)`` skips the BFS.
    """
    grid, positions, goals = checked_instance(grid, positions, goals, "position")
    inst = labeling_instance(grid, goals, dist)
    if priorities is None:
        prio = initial_priorities(inst, inst.flat(positions))
    else:
        prio = np.asarray(priorities, dtype=np.float64)
        if prio.shape != (len(goals),):
            raise ValueError(f"priorities must have shape ({len(goals)},), got {prio.shape}")
        prio = prio.tolist()
    return _pibt_actions(inst, positions, prio, None if seed is None else random.Random(seed))


class PIBTLabeler:
    """PIBT run alongside one rollout: call it with the positions at every step, in order.

    It keeps PIBT's running priorities (start: ``dist / free cells``; then +1 for every step an agent is
    off its goal, back to the fraction when on it) and a seeded tie-breaking stream (``seed=None``: ties
    without chance), so agents that stay blocked gain priority and oscillations break up. Along its own
    rollout it is plain PIBT with the swap technique (``pibt_solve(..., swap=True)``: 99% solved at 64
    agents on 40x40); along a learner's rollout it labels every state with what PIBT would do there given
    the history so far.

    With ``stall_steps`` > 0, an agent that has stood off its goal for that many steps in a row decides
    before all others, and stalled agents among themselves by cell (the higher flat index first). PIBT's own
    order rests on how long each agent has been off its goal and on its start distance, which its neighbour
    cannot observe, so a head-on pair that a learner has frozen gets "who backs off" labels that look like
    a coin flip from either side; this order is one both can tell from their offset to each other.
    """

    def __init__(self, grid: np.ndarray, goals: np.ndarray, dist: np.ndarray | None = None, seed: int | None = 0,
                 stall_steps: int = 0):
        self.grid, _, self.goals = checked_instance(grid, goals, goals, "goal")
        self.inst = labeling_instance(self.grid, self.goals, dist)
        self.rng = random.Random(seed) if seed is not None else None  # None: ties without chance
        self.priorities: list[float] | None = None
        self.stall_steps = stall_steps
        self.still: list[int] = []  # steps each agent has stood on its current cell
        self.config: list[int] = []

    def __call__(self, positions: np.ndarray) -> np.ndarray:
        _, positions, _ = checked_instance(self.grid, positions, self.goals, "position")
        config = self.inst.flat(positions)
        if self.priorities is None:
            self.priorities = initial_priorities(self.inst, config)
            self.still = [0] * len(config)
        else:
            self.priorities = next_priorities(self.priorities, config, self.inst.goals)
            self.still = [n + 1 if v == u else 0 for n, v, u in zip(self.still, config, self.config, strict=True)]
        self.config = config
        priorities = self.priorities
        if self.stall_steps > 0:
            top = max(priorities) + 1.0
            priorities = [top + (v + 1) / (self.inst.num_cells + 1) if n >= self.stall_steps and v != g else p
                          for p, n, v, g in zip(priorities, self.still, config, self.inst.goals, strict=True)]
        return _pibt_actions(self.inst, positions, priorities, self.rng)


def plan_actions(plan: np.ndarray) -> np.ndarray:
    """Actions (T, n) that take each configuration of a plan (T+1, n, 2) to the next one."""
    plan = np.asarray(plan, dtype=np.int64)
    if plan.ndim != 3 or plan.shape[2] != 2:
        raise ValueError(f"plan must have shape (T+1, n, 2), got {plan.shape}")
    delta = plan[1:] - plan[:-1]
    match = (delta[..., None, :] == ACTIONS).all(axis=-1)
    if not match.any(axis=-1).all():
        t, i = np.argwhere(~match.any(axis=-1))[0]
        raise ValueError(f"plan moves agent {i} by {delta[t, i].tolist()} at step {t}: not one action")
    return match.argmax(axis=-1).astype(np.int64)


def unsolvable_cases(cases: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], max_cells: int = 60,
                     time_limit_s: float = 20.0) -> list[int]:
    """Indices of cases that no policy can solve within the episode limit, found where proof is cheap.

    The generation rule (start and goal in one connected component) admits instances such as two agents in
    a dead-end corridor that must pass each other. For each free component of at most ``max_cells`` cells
    holding two or more agents, LaCAM (complete) searches that component's agents alone; ending without a
    plan before its time limit proves the case unsolvable. Larger components are not searched (not proved
    either way), so this is a lower bound on the unsolvable cases.
    """
    found = []
    for index, (grid, starts, goals) in enumerate(cases):
        labels, _ = ndimage.label(grid == 0)
        group = labels[starts[:, 0], starts[:, 1]]
        sizes = np.bincount(labels.ravel())
        for label in np.unique(group):
            members = np.flatnonzero(group == label)
            if len(members) < 2 or sizes[label] > max_cells:
                continue
            started = time.perf_counter()
            plan = solve(grid, starts[members], goals[members], default_max_steps(*grid.shape), time_limit_s)
            if plan is None and time.perf_counter() - started < time_limit_s:
                found.append(index)
                break
    return found

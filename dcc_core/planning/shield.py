"""Shielded execution: CS-PIBT over the policy's own preferences (Veerapaneni et al., ICAPS 2024).

Without a shield the world resolves a conflict the naive way: colliding movers stay where they are, so a
policy that keeps proposing the same blocked move freezes. CS-PIBT replaces that rule: each step, PIBT
(``dcc_core.planning.expert.PIBT``, the expert's own) runs with every agent's candidate cells ordered by its Q
values, best first, and PIBT's priorities (+1 per step off the goal, back to a fraction on it). The joint
move it returns has no vertex and no swap conflict, agents in the way are pushed aside, and an agent keeps
its top choice wherever that does not conflict with the others' moves.

Reachability. PIBT brings every agent to its goal on a biconnected map because the agent with the highest
priority walks a shortest path; learned preferences lose that. So an agent that has not got closer to its
goal in the last ``stall_steps`` steps, and with ``top_priority`` the agent of the highest priority, takes
PIBT's own distance order (with its swap technique) instead of its Q order.

Rescue. PIBT's guarantee needs a biconnected map; in corridors a group can still fall into a livelock that
no priority order leaves (two agents trading a corridor mouth back and forth). When some agent off its goal
has not come closer to it for ``rescue_after`` steps, or the group as a whole has stalled (``GroupStall``: the
count of agents on their goals at the same time has not passed its best for ``rescue_after`` steps while some
agent left its goal in that time, agents taking turns on their goals), the shield asks the expert
(``expert.solve``, LaCAM, with a budget of search iterations rather than seconds, so every machine plans the
same) for a joint plan from the current configuration and executes its next ``rescue_steps`` steps; then the
agents' own preferences resume. A rescue overrides the policy for every agent, so the count of rescued steps is
reported beside the shield's changed actions.

``cs_pibt`` is a pure function of (grid, positions, goals, Q values, priorities, which agents take the
distance order); ``CSPIBTShield`` carries the history along one episode (priorities and distances) and is
what ``dcc-eval --shield cs-pibt`` and the ROS simulator (``dcc-swarm --shield cs-pibt``) run.
Ties are broken without chance: equal Q values by action order, PIBT's distance order as the expert's
``seed=None`` labeler breaks them.
"""

from __future__ import annotations

import argparse
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dcc_core.planning.distributed_shield import (
    DEFAULT_COMMIT_DEPTH,
    DEFAULT_FLOOD_ROUNDS,
    DEFAULT_RESCUE_AFTER,
    DEFAULT_RESCUE_STEPS,
    DEFAULT_STALL_STEPS,
    check_shield_settings,
)
from dcc_core.planning.expert import (
    PIBT,
    FlatInstance,
    SolverConfig,
    checked_instance,
    initial_priorities,
    next_priorities,
    plan_actions,
    priority_order,
    solve,
)
from dcc_core.world.grid import ACTIONS, NUM_ACTIONS, STAY, distance_maps

__all__ = [
    "DEFAULT_RESCUE_AFTER",
    "DEFAULT_RESCUE_ITERATIONS",
    "DEFAULT_RESCUE_STEPS",
    "DEFAULT_STALL_STEPS",
    "NO_RESCUE",
    "SHIELDS",
    "CSPIBTShield",
    "GroupStall",
    "ShieldConfig",
    "add_shield_arguments",
    "cs_pibt",
    "shield_config",
]

SHIELDS = ("none", "cs-pibt", "distributed")
# The bare CS-PIBT rule (``CSPIBTShield``'s default, the planning teacher's) has no rescue; ShieldConfig, which every
# CLI and node builds, defaults to DEFAULT_RESCUE_AFTER.
NO_RESCUE = 0
# The settings both shields share live with the distributed one, which the agents import without the planner.
DEFAULT_RESCUE_ITERATIONS = 4000


def _preferences(inst: FlatInstance, config: list[int], q: np.ndarray, pinned: np.ndarray) -> list[list[int]]:
    """Each agent's candidate cells in its Q order (stable: ties by action order), moves into obstacles or
    off the map left out; a pinned agent's only candidate is its own cell."""
    width = inst.width
    step = [int(dx * width + dy) for dx, dy in ACTIONS]
    ranked = np.argsort(-q, axis=1, kind="stable").tolist()
    prefs = []
    for i, v in enumerate(config):
        if pinned[i]:
            prefs.append([v])
            continue
        free = inst.neighbours[v]
        cells = []
        for a in ranked[i]:
            u = v + step[a]
            # A move off the map can wrap to a free cell of the next row: only neighbours of v count.
            if a == STAY or u in free:
                cells.append(u)
        prefs.append(cells)
    return prefs


def _keep_top_choices(inst: FlatInstance, config: list[int], nxt: list[int], prefs: list[list[int] | None],
                      order: Sequence[int]) -> None:
    """Give every agent with its own preferences its top choice wherever the others' moves leave it free.

    PIBT can deny a top choice that ends up free: a pusher first reserves our cell (so its own cell is
    barred to us, a swap), then takes another way. In priority order, repeated until nothing changes (a move
    frees a cell another agent may want); each change keeps the configuration conflict-free."""
    owner = {u: i for i, u in enumerate(nxt)}
    now = {v: i for i, v in enumerate(config)}
    changed = True
    while changed:
        changed = False
        for i in order:
            want = prefs[i]
            if want is None or nxt[i] == want[0]:
                continue
            u, v = want[0], config[i]
            k = now.get(u, -1)
            if u in owner or (k >= 0 and nxt[k] == v):
                continue  # taken, or a swap with the agent standing there
            del owner[nxt[i]]
            owner[u] = i
            nxt[i] = u
            changed = True


def _actions(inst: FlatInstance, config: list[int], nxt: list[int]) -> np.ndarray:
    delta = {int(dx * inst.width + dy): a for a, (dx, dy) in enumerate(ACTIONS)}
    return np.array([delta[u - v] for v, u in zip(config, nxt, strict=True)], dtype=np.int64)


def _shield_step(inst: FlatInstance, pibt: PIBT, config: list[int], q: np.ndarray, priorities: list[float],
                 distance_order: np.ndarray, pinned: np.ndarray) -> np.ndarray:
    order = priority_order(priorities)
    q_prefs = _preferences(inst, config, q, pinned)
    prefs: list[list[int] | None] = [None if distance_order[i] and not pinned[i] else p
                                     for i, p in enumerate(q_prefs)]
    # Pinned agents are fixed in advance (LaCAM's constraints), so no push and no swap-technique pull moves them.
    fixed = [(i, config[i]) for i in np.flatnonzero(pinned).tolist()]
    nxt = pibt.step(config, order, fixed, prefs)
    assert nxt is not None  # every agent may stay, and the pinned cells are distinct: PIBT always succeeds
    _keep_top_choices(inst, config, nxt, prefs, order)
    return _actions(inst, config, nxt)


def _checked_q(q_values: np.ndarray, n: int) -> np.ndarray:
    q = np.asarray(q_values, dtype=np.float64)
    if q.shape != (n, NUM_ACTIONS):
        raise ValueError(f"q_values must have shape ({n}, {NUM_ACTIONS}), got {q.shape}")
    if not np.isfinite(q).all():
        agent = int(np.argwhere(~np.isfinite(q))[0, 0])
        raise ValueError(f"q_values must be finite, got a non-finite value for agent {agent}")
    return q


def _mask(mask: np.ndarray | None, n: int, name: str) -> np.ndarray:
    if mask is None:
        return np.zeros(n, dtype=bool)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {mask.shape}")
    return mask


def cs_pibt(grid: np.ndarray, positions: np.ndarray, goals: np.ndarray, q_values: np.ndarray,
            priorities: np.ndarray, distance_order: np.ndarray | None = None,
            pinned: np.ndarray | None = None) -> np.ndarray:
    """One CS-PIBT step: int64 actions (n,) that the world applies without any collision.

    ``q_values`` (n, 5): each agent's preference over the actions (higher first; ties by action order).
    ``priorities`` (n,): higher decides first (ties to the lower index), as PIBT's. ``distance_order`` (n,)
    bool: these agents take PIBT's distance order (with the swap technique) instead of their Q order.
    ``pinned`` (n,) bool: these agents stay and cannot be pushed (an agent that sent no action).
    """
    grid, positions, goals = checked_instance(grid, positions, goals, "position")
    n = len(positions)
    q = _checked_q(q_values, n)
    prio = np.asarray(priorities, dtype=np.float64)
    if prio.shape != (n,) or not np.isfinite(prio).all():
        raise ValueError(f"priorities must be {n} finite numbers, got shape {prio.shape}")
    inst = FlatInstance(grid, goals, distance_maps(grid, goals))
    return _shield_step(inst, PIBT(inst, None), inst.flat(positions), q, prio.tolist(),
                        _mask(distance_order, n, "distance_order"), _mask(pinned, n, "pinned"))


class GroupStall:
    """Whether a group of agents has stopped progressing towards its goals, from one on-goal mask per step.

    Progress is the group's: the number of its agents on their goals at the same time passing its best so far.
    The group is stalled when that has not happened for ``after`` steps and some agent left its goal within the
    last ``after`` steps: agents taking turns on their goals (one steps off to let another through, and back), a
    livelock that a per-agent measure misses, since touching its goal counts as progress for the agent. A flat
    count with no agent leaving is a group still walking to its goals, not stalled (an agent that stops getting
    closer is the per-agent rule's). ``after=0``: never stalled. Pure bookkeeping over the masks it is given
    (all agents, or a neighbourhood's); ``restart`` opens a new window (after a rescue), the best is kept.
    """

    def __init__(self, after: int) -> None:
        if after < 0:
            raise ValueError(f"after must be >= 0, got {after}")
        self.after = after
        self.best = -1  # most agents on their goals at the same time so far
        self.since_best = 0  # steps since the count last passed its best
        self.since_left: int | None = None  # steps since an agent last left its goal; None: none in the window
        self._previous: np.ndarray | None = None

    def update(self, on_goal: np.ndarray) -> bool:
        """Take this step's on-goal mask (bool, one per agent, same agents every step); True: stalled."""
        on_goal = np.asarray(on_goal, dtype=bool)
        if self._previous is not None and on_goal.shape != self._previous.shape:
            raise ValueError(f"on_goal must have shape {self._previous.shape}, got {on_goal.shape}")
        count = int(on_goal.sum())
        if count > self.best:
            self.best, self.since_best = count, 0
        else:
            self.since_best += 1
        if self._previous is not None and (self._previous & ~on_goal).any():
            self.since_left = 0
        elif self.since_left is not None:
            self.since_left += 1
        self._previous = on_goal.copy()
        return self.stalled

    @property
    def stalled(self) -> bool:
        return (self.after > 0 and self.since_best >= self.after and self.since_left is not None
                and self.since_left < self.after)

    def restart(self) -> None:
        """Open a new window: the next stall needs another ``after`` steps without the best passed."""
        self.since_best, self.since_left = 0, None


class CSPIBTShield:
    """CS-PIBT along one episode: call it at every step with the positions and the agents' Q values.

    It keeps PIBT's running priorities (start: distance / free cells; then +1 per step off the goal, back to
    the fraction on it) and each agent's distance to its goal over the last ``stall_steps`` steps: an agent
    whose distance now is no smaller than ``stall_steps`` steps ago (and that is off its goal) takes PIBT's
    distance order; so does the top-priority agent when ``top_priority``. ``stall_steps=0``: never.
    An agent that has not come closer to its goal than ever before for ``rescue_after`` steps starts a rescue
    (module docstring); so does, with ``group_rescue``, a ``GroupStall`` of all agents over ``rescue_after`` steps;
    ``rescue_after=0``: never.
    """

    def __init__(self, grid: np.ndarray, goals: np.ndarray, dist: np.ndarray | None = None,
                 stall_steps: int = DEFAULT_STALL_STEPS, top_priority: bool = False,
                 rescue_after: int = NO_RESCUE, rescue_steps: int = DEFAULT_RESCUE_STEPS,
                 rescue_iterations: int = DEFAULT_RESCUE_ITERATIONS, group_rescue: bool = True) -> None:
        check_shield_settings(stall_steps, rescue_after, rescue_steps, rescue_iterations=rescue_iterations)
        self.grid, _, self.goals = checked_instance(grid, goals, goals, "goal")
        dist = distance_maps(self.grid, self.goals) if dist is None else np.asarray(dist)
        self.inst = FlatInstance(self.grid, self.goals, dist)
        self.pibt = PIBT(self.inst, None)
        self.stall_steps = stall_steps
        self.top_priority = top_priority
        self.priorities: list[float] | None = None
        self.history: deque[np.ndarray] = deque(maxlen=stall_steps + 1)
        self.changed = 0  # actions the shield changed so far (executed != proposed)
        self.rescue_after = rescue_after
        self.rescue_steps = rescue_steps
        self.rescue_iterations = rescue_iterations
        self.rescues = 0  # rescue plans made
        self.rescued_steps = 0  # steps executed from a rescue plan
        self._best: np.ndarray | None = None  # each agent's smallest distance to its goal so far
        self._stuck: np.ndarray | None = None  # steps since that distance last fell (0 on the goal)
        self._plan: np.ndarray | None = None  # (T+1, n, 2) configurations of the rescue under way
        self._plan_actions: np.ndarray | None = None
        self._plan_offset = 0
        self.group_rescue = group_rescue
        self._group = GroupStall(rescue_after if group_rescue else 0)  # agents taking turns on their goals

    def __call__(self, positions: np.ndarray, q_values: np.ndarray, proposed: np.ndarray | None = None,
                 pinned: np.ndarray | None = None) -> np.ndarray:
        """Actions for this step. ``proposed`` (the agents' own actions) only feeds the ``changed`` count."""
        _, positions, _ = checked_instance(self.grid, positions, self.goals, "position")
        n = len(positions)
        q = _checked_q(q_values, n)
        config = self.inst.flat(positions)
        if self.priorities is None:
            self.priorities = initial_priorities(self.inst, config)
        else:
            self.priorities = next_priorities(self.priorities, config, self.inst.goals)
        dist = np.array([self.inst.dist[i][v] for i, v in enumerate(config)])
        self.history.append(dist)
        distance_order = np.zeros(n, dtype=bool)
        if self.stall_steps > 0 and len(self.history) > self.stall_steps:
            distance_order = (dist >= self.history[0]) & (dist > 0)
        if self.top_priority:
            distance_order[priority_order(self.priorities)[0]] = True
        pinned = _mask(pinned, n, "pinned")
        actions = self._rescue(positions, dist, pinned)
        if actions is None:
            actions = _shield_step(self.inst, self.pibt, config, q, self.priorities, distance_order, pinned)
        if proposed is not None:
            self.changed += int((actions != np.asarray(proposed)).sum())
        return actions


    def retarget(self, goals: np.ndarray, dist: np.ndarray, changed: np.ndarray) -> None:
        """Lifelong: the agents in ``changed`` have new goals (``dist`` their distance maps). Their priority goes
        back to its fraction (PIBT's reset on reaching a goal); their stall and rescue history restarts, since
        distances to another goal do not compare; a rescue under way (planned for the old goals) ends."""
        self.goals = np.asarray(goals, dtype=np.int64).copy()
        width = self.inst.width
        for i in np.flatnonzero(changed).tolist():
            self.inst.goals[i] = int(self.goals[i, 0] * width + self.goals[i, 1])
            self.inst.dist[i] = np.asarray(dist[i]).ravel().tolist()
            if self.priorities is not None:
                self.priorities[i] = self.priorities[i] - int(self.priorities[i]) - 1.0  # the next step adds 1
        never = np.iinfo(np.int64).max
        for past in self.history:
            past[changed] = never  # "no closer than stall_steps ago" cannot hold against another goal
        if self._best is not None:
            self._best[changed] = never
            self._stuck[changed] = 0
        self._plan = None

    def _rescue(self, positions: np.ndarray, dist: np.ndarray, pinned: np.ndarray) -> np.ndarray | None:
        """This step's actions from a rescue plan, or None to shield the agents' own preferences."""
        if self._best is None:
            self._best, self._stuck = dist.copy(), np.zeros(len(dist), dtype=np.int64)
        else:
            closer = dist < self._best
            self._best = np.minimum(self._best, dist)
            self._stuck = np.where(closer | (dist == 0), 0, self._stuck + 1)
        group_stalled = self._group.update(dist == 0)
        on_plan = (self._plan is not None and self._plan_offset < min(len(self._plan_actions), self.rescue_steps)
                   and np.array_equal(self._plan[self._plan_offset], positions))
        if not on_plan:
            self._plan = None
            # An agent that sent no action cannot follow a joint plan: no rescue while one is pinned.
            stuck = self._stuck.max() >= self.rescue_after or group_stalled
            if self.rescue_after == 0 or pinned.any() or not stuck:
                return None
            self._stuck[:] = 0  # the next rescue waits another rescue_after steps, found or not
            self._group.restart()
            plan = solve(self.grid, positions, self.goals, max_steps=512, time_limit_s=float("inf"),
                         config=SolverConfig(max_iterations=self.rescue_iterations))
            if plan is None or len(plan) < 2:
                return None
            self.rescues += 1
            self._plan, self._plan_actions, self._plan_offset = plan, plan_actions(plan), 0
        actions = self._plan_actions[self._plan_offset]
        self._plan_offset += 1
        self.rescued_steps += 1
        return actions.copy()


@dataclass(frozen=True)
class ShieldConfig:
    """Which shield an evaluation or a simulator runs, and its settings (picklable, for worker processes)."""

    name: str = "none"
    stall_steps: int = DEFAULT_STALL_STEPS
    top_priority: bool = False
    rescue_after: int = DEFAULT_RESCUE_AFTER  # NO_RESCUE (0): never
    rescue_steps: int = DEFAULT_RESCUE_STEPS
    rescue_iterations: int = DEFAULT_RESCUE_ITERATIONS
    # "distributed" (dcc_core.planning.distributed_shield): announce rounds and the longest commit chain.
    flood_rounds: int = DEFAULT_FLOOD_ROUNDS
    commit_depth: int = DEFAULT_COMMIT_DEPTH
    message_loss: float = 0.0  # in-process only: the share of shield messages dropped at random (seeded)

    def __post_init__(self) -> None:
        if self.name not in SHIELDS:
            raise ValueError(f"unknown shield {self.name!r}: expected one of {', '.join(SHIELDS)}")
        check_shield_settings(self.stall_steps, self.rescue_after, self.rescue_steps, self.flood_rounds,
                              self.commit_depth, self.rescue_iterations, self.message_loss)

    def make(self, grid: np.ndarray, goals: np.ndarray, dist: np.ndarray | None = None) -> CSPIBTShield | None:
        """The shield for one episode (central: ``CSPIBTShield``; "distributed": the in-process round simulator of
        ``dcc_core.planning.distributed_shield``); None for "none"."""
        if self.name == "none":
            return None
        if self.name == "distributed":
            from dcc_core.planning.distributed_shield import DistributedShield

            return DistributedShield(goals, self.stall_steps, self.flood_rounds, self.commit_depth,
                                     message_loss=self.message_loss, rescue_after=self.rescue_after,
                                     rescue_steps=self.rescue_steps)
        return CSPIBTShield(grid, goals, dist, self.stall_steps, self.top_priority, self.rescue_after,
                            self.rescue_steps, self.rescue_iterations)


def add_shield_arguments(parser: argparse.ArgumentParser, default: str = "none") -> None:
    """The shield flags of every CLI that runs episodes (dcc-eval, dcc-swarm); ``shield_config`` turns them into
    the checked ShieldConfig. ``default``: the ``--shield`` a run gets without the flag."""
    parser.add_argument("--shield", choices=SHIELDS, default=default,
                        help="learned policies: cs-pibt makes every step collision-free by CS-PIBT over the policy's "
                             "Q values (central); distributed: the agents agree on their moves among themselves; "
                             f"none: the world's own rule, the paper's setting (default {default})")
    parser.add_argument("--shield-stall-steps", type=int, default=DEFAULT_STALL_STEPS,
                        help="an agent no closer to its goal than this many steps ago takes PIBT's distance order "
                             f"(0: never; default {DEFAULT_STALL_STEPS})")
    parser.add_argument("--shield-top-priority", action="store_true",
                        help="cs-pibt: the top-priority agent always takes PIBT's distance order")
    parser.add_argument("--shield-rescue-after", type=int, default=DEFAULT_RESCUE_AFTER,
                        help="when an agent has not come closer to its goal for this many steps, rescue: cs-pibt runs "
                             "the expert's plan for a while, distributed: that agent plans for the agents in its field "
                             f"of view (0: never; default {DEFAULT_RESCUE_AFTER})")
    parser.add_argument("--shield-rescue-steps", type=int, default=DEFAULT_RESCUE_STEPS,
                        help=f"steps of the plan a rescue executes (default {DEFAULT_RESCUE_STEPS})")
    parser.add_argument("--shield-flood-rounds", type=int, default=DEFAULT_FLOOD_ROUNDS,
                        help="distributed: announce rounds, how many hops of neighbours an agent plans with "
                             f"(default {DEFAULT_FLOOD_ROUNDS})")
    parser.add_argument("--shield-commit-depth", type=int, default=DEFAULT_COMMIT_DEPTH,
                        help=f"distributed: the longest chain of commits (default {DEFAULT_COMMIT_DEPTH})")


def shield_config(args: argparse.Namespace, message_loss: float = 0.0) -> ShieldConfig:
    """The ShieldConfig of ``add_shield_arguments``' flags; raises ValueError (ShieldConfig's check) when one is
    out of range."""
    return ShieldConfig(args.shield, args.shield_stall_steps, args.shield_top_priority, args.shield_rescue_after,
                        args.shield_rescue_steps, flood_rounds=args.shield_flood_rounds,
                        commit_depth=args.shield_commit_depth, message_loss=message_loss)

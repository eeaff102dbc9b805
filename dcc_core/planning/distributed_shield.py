"""The distributed shield: agents agree on a conflict-free joint move among themselves, over messages.

After ``decide`` each agent has its Q values. The central shield (``dcc_core.planning.shield``) turns all of them into
one joint move in one place; here every agent does its own part, talking only to the agents that could claim
the same cells this step: those within Manhattan distance 2 (all inside each other's field of view).

Per step, in rounds (``ShieldAgent`` is one agent's state machine; ``run_rounds`` plays all of them in one
process with injectable message faults; the ROS agents drive the same state machine over topics):

1. **Announce** (``flood_rounds`` rounds, default 2). Round 1: each agent sends its view (cell, priority,
   candidate cells best first, the ids of its own distance-2 neighbours) to every distance-2 neighbour. Each
   later round forwards the views learnt in the round before. After them an agent knows every agent within
   ``flood_rounds`` hops of the conflict graph.
2. **Plan.** Each agent runs CS-PIBT (PIBT's push with priority inheritance over the candidates, then
   every agent keeps its top choice where it is free) over the agents it knows; agents it sees in its field of
   view but knows nothing about stand still and cannot be pushed. Its own cell in that plan is its *intent*.
   Two agents in different connected parts of the conflict graph can never claim one cell or swap, so when an
   agent knows its whole part the plan is exactly the central CS-PIBT's there.
3. **Intent** (1 round): each agent sends its intent to every distance-2 neighbour.
4. **Commit** (event driven, chains up to ``commit_depth`` long). A move into cell ``u`` is committed only if
   every other agent that could claim ``u`` has sent an intent that is not ``u``, and, when ``u`` is occupied,
   its occupant has committed a move to a cell other than ours. A move into a free cell commits at depth 1,
   behind a depth-``d`` commit at depth ``d + 1``. An agent that cannot commit (a conflicting or missing
   intent, its occupant stays, a cycle, a chain too long, a bounded wait that ran out) stays, and tells the
   agents that intended its cell. A commit is final.

What is guaranteed: a stay never collides (nobody enters a cell without its occupant's commit to leave it), two
committed moves never share a cell (each saw the other's intent), and never swap (the commit names the target).
So a lost, late, duplicated or forged message can only make agents stay. Not guaranteed: that a crowd larger
than ``flood_rounds`` hops plans as the central shield would (plans that disagree end in stays), and rotations
(a cycle of moves, e.g. four agents around a 2x2 block) always freeze.

Priorities, the stall rule and livelock breaking are kept by each agent (``ShieldMemory``): a priority that
grows by one per step off the goal (PIBT's rule, back to a per-agent fraction on the goal); the distance to the
goal tracked from the observation's heuristic channels (every move changes the BFS distance by one); an agent
no closer to its goal than ``stall_steps`` steps ago ranks its candidates by distance instead of by Q value.
"""

from __future__ import annotations

import random
import struct
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from scipy import ndimage

from dcc_core.world.grid import ACTIONS, FOV_RADIUS, NUM_ACTIONS, STAY

__all__ = [
    "DEFAULT_COMMIT_DEPTH",
    "DEFAULT_FLOOD_ROUNDS",
    "DEFAULT_RESCUE_AFTER",
    "DEFAULT_RESCUE_STEPS",
    "DEFAULT_STALL_STEPS",
    "Commit",
    "DistributedShield",
    "Fault",
    "Intent",
    "Kind",
    "RoundStats",
    "ShieldAgent",
    "ShieldMemory",
    "ShieldView",
    "candidate_cells",
    "check_shield_settings",
    "decode_payload",
    "encode_payload",
    "kind_of",
    "local_cs_pibt",
    "run_rounds",
    "step_action",
]

Cell = tuple[int, int]
DEFAULT_FLOOD_ROUNDS = 2
DEFAULT_COMMIT_DEPTH = 16
# Shared with the central shield (dcc_core.planning.shield); chosen on the validation sets (data/validation), see
# docs/shield.md and docs/experiments.md.
DEFAULT_STALL_STEPS = 8
DEFAULT_RESCUE_AFTER = 24
DEFAULT_RESCUE_STEPS = 16
CONFLICT_RADIUS = 2  # Manhattan: two agents farther apart can neither claim one cell nor swap
_GOLDEN = 0.6180339887498949
PLAN_PRIORITY = 1e6  # added to the priority of an agent on a rescue plan
RESCUE_ITERATIONS = 2000  # LaCAM's budget for a local plan (iterations, not seconds: every run plans alike)


def check_shield_settings(stall_steps: int, rescue_after: int, rescue_steps: int,
                          flood_rounds: int = DEFAULT_FLOOD_ROUNDS, commit_depth: int = DEFAULT_COMMIT_DEPTH,
                          rescue_iterations: int = 1, message_loss: float = 0.0) -> None:
    """The one check of the shields' settings, for ShieldConfig and for a ROS agent (which imports no central
    shield); raises ValueError naming the setting."""
    if stall_steps < 0:
        raise ValueError(f"shield stall steps must be >= 0, got {stall_steps}")
    if rescue_after < 0:
        raise ValueError(f"shield rescue-after must be >= 0, got {rescue_after}")
    if not 0.0 <= message_loss < 1.0:
        raise ValueError(f"shield message loss must be in [0, 1), got {message_loss}")
    if flood_rounds < 1 or commit_depth < 1:
        raise ValueError(f"shield flood rounds and commit depth must be >= 1, got {flood_rounds} and {commit_depth}")
    if rescue_steps < 1 or rescue_iterations < 1:
        raise ValueError(f"shield rescue steps and iterations must be >= 1, got {rescue_steps} and "
                         f"{rescue_iterations}")


def _manhattan(a: Cell, b: Cell) -> int:
    return abs(a[0] - b[0]) + abs(a[1] - b[1])


def _chebyshev(a: Cell, b: Cell) -> int:
    return max(abs(a[0] - b[0]), abs(a[1] - b[1]))


@dataclass(frozen=True)
class ShieldView:
    """What one agent announces about itself."""

    agent: int
    cell: Cell
    priority: float
    candidates: tuple[Cell, ...]  # next cells, best first; a pinned agent's only one is its own cell
    neighbours: tuple[int, ...]  # its agents within Manhattan distance 2, ascending
    goal: Cell = (-1, -1)  # for a local plan's subgoals
    leading: bool = False  # this step it plans a rescue for the agents it knows in its field of view


@dataclass(frozen=True)
class Intent:
    cell: Cell


@dataclass(frozen=True)
class Commit:
    cell: Cell | None  # None: stays
    depth: int = 0


@dataclass(frozen=True)
class Plan:
    """A rescue leader's plan for one agent: the cells from the next step on (empty: no plan)."""

    path: tuple[Cell, ...]


class Kind(IntEnum):
    """A shield message's kind (the ``kind`` field of ``dcc_msgs/ShieldMessage``)."""

    ANNOUNCE = 0
    INTENT = 1
    COMMIT = 2
    PLAN = 3


Payload = tuple[ShieldView, ...] | Intent | Commit | Plan


# --- the plan: CS-PIBT over the agents one knows -------------------------------------------------------


def local_cs_pibt(views: Mapping[int, ShieldView], fixed: Iterable[tuple[int, Cell]] = ()) -> dict[int, Cell]:
    """CS-PIBT over ``views``: each agent's next cell, no vertex and no swap conflict.

    ``fixed``: agents that stay where they are and cannot be pushed (agents seen but not known, pinned ones).
    PIBT's push exactly as ``dcc_core.planning.expert.PIBT.step`` runs it with given preferences (priority order,
    ties to the lower id), then each agent's top choice wherever the others' moves leave it free, as
    ``dcc_core.planning.shield`` does; so over a whole connected part of the conflict graph this equals ``cs_pibt``.
    """
    occ_now: dict[Cell, int] = {v.cell: i for i, v in views.items()}
    occ_next: dict[Cell, int] = {}
    nxt: dict[int, Cell] = {}
    cell_of = {i: v.cell for i, v in views.items()}
    for i, c in fixed:
        occ_now[c] = i
        occ_next[c] = i
        nxt[i] = c
        cell_of[i] = c

    def push(i: int) -> bool:
        v = cell_of[i]
        for u in views[i].candidates:
            if u in occ_next:
                continue  # vertex conflict
            k = occ_now.get(u, -1)
            if k >= 0 and nxt.get(k) == v:
                continue  # swap with an agent that already moves into our cell
            occ_next[u] = i
            nxt[i] = u
            if k >= 0 and k != i and k not in nxt and not push(k):
                continue  # the occupant could not leave: try our next candidate
            return True
        occ_next[v] = i  # nowhere to go: stay (this may take back a cell reserved for us by a failed parent)
        nxt[i] = v
        return False

    order = sorted(views, key=lambda i: (-views[i].priority, i))
    for i in order:
        if i not in nxt:
            push(i)
    # Keep top choices (see dcc_core.planning.shield._keep_top_choices), repeated until nothing changes.
    owner = {u: i for i, u in nxt.items()}
    changed = True
    while changed:
        changed = False
        for i in order:
            u, v = views[i].candidates[0], cell_of[i]
            if nxt[i] == u:
                continue
            k = occ_now.get(u, -1)
            if u in owner or (k >= 0 and nxt.get(k) == v):
                continue
            del owner[nxt[i]]
            owner[u] = i
            nxt[i] = u
            changed = True
    return {i: nxt[i] for i in views}


# --- what each agent keeps from step to step --------------------------------------------------------


def _fov_index(dx: int, dy: int) -> tuple[int, int]:
    return FOV_RADIUS + dx, FOV_RADIUS + dy


def candidate_cells(cell: Cell, goal: Cell, fov: np.ndarray, q_values: np.ndarray | None,
                    distance_order: bool = False) -> tuple[Cell, ...]:
    """An agent's next cells, best first, from its own observation: its Q order (ties by action order), or the
    order of its distance to the goal (closer first, then staying, then farther; ties by action order).

    A neighbouring cell is a move only if it is free and on the map: its obstacle channel is 0 and it is the goal
    or lowers the distance somewhere (every free cell of the goal's component but the goal does; off-map cells
    read 0 in every channel)."""
    fov = np.asarray(fov, dtype=bool)
    rows: list[tuple[float, int, Cell]] = []
    for a, (dx, dy) in enumerate(ACTIONS.tolist()):
        u = (cell[0] + dx, cell[1] + dy)
        if a != STAY:
            fx, fy = _fov_index(dx, dy)
            if fov[1, fx, fy] or not (u == goal or fov[2:6, fx, fy].any()):
                continue
        if distance_order:
            key = 0.0 if a == STAY else (-1.0 if fov[2 + a, FOV_RADIUS, FOV_RADIUS] else 1.0)
        else:
            key = -float(q_values[a]) if q_values is not None else 0.0
        rows.append((key, a, u))
    rows.sort(key=lambda r: (r[0], r[1]))
    return tuple(u for _, _, u in rows)


class ShieldMemory:
    """One agent's shield state along an episode: its priority and its distance to the goal over time.

    The priority is PIBT's: +1 per step off the goal, back to the agent's own fraction on it (a fixed, distinct
    fraction per id, so priorities never tie). The distance is tracked relative to the start from the
    observation's heuristic channels: a step in a direction whose channel is set lowers it by one, any other
    move raises it by one. ``stalled``: no closer to the goal than ``stall_steps`` steps ago (and off it).
    """

    def __init__(self, agent: int, stall_steps: int, rescue_after: int = 0, rescue_steps: int = 1) -> None:
        self.agent = agent
        self.stall_steps = stall_steps
        self.rescue_after = rescue_after
        self.rescue_steps = rescue_steps
        self.steps = 0
        self.best = 0  # the smallest distance so far (relative to the start)
        self.stuck = 0  # steps off the goal since ``best`` last fell; counted across visits to the goal
        self.leading = False  # this step: plans a rescue for its neighbourhood
        self.rescues = 0  # rescues this agent led
        self.plan: dict[int, tuple[Cell, Cell]] = {}  # step -> (where it stands, where it moves) of a plan
        self.planned_steps = 0  # steps it moved by a plan
        self.detour_left = 0
        self.detours = 0
        self.fraction = (agent * _GOLDEN) % 1.0
        self.priority: float | None = None
        self.distance = 0  # relative to the start
        self.history: deque[int] = deque(maxlen=stall_steps + 1)
        self._cell: Cell | None = None
        self._bits: tuple[bool, ...] = ()
        self.on_goal = False

    def retarget(self) -> None:
        """A new goal (lifelong): the priority goes back to the fraction at the next observation (PIBT's reset on
        reaching a goal); the distance, measured from the old goal's channels, restarts at 0 with its history;
        a plan for the old goal ends."""
        self.priority = self.fraction - 1.0  # ``observe`` adds 1 off the goal
        self.distance = self.best = self.stuck = 0
        self.history.clear()
        self.plan.clear()
        self._cell = None  # the next observation's move is not compared with the old goal's channels

    def observe(self, cell: Cell, goal: Cell, fov: np.ndarray) -> None:
        """Take this step's observation (call once per step, before ``view``)."""
        self.on_goal = cell == goal
        if self.priority is None:
            self.priority = self.fraction
        else:
            self.priority = self.fraction if self.on_goal else self.priority + 1.0
        if self._cell is not None and cell != self._cell:
            delta = (cell[0] - self._cell[0], cell[1] - self._cell[1])
            moves = [tuple(a) for a in ACTIONS.tolist()[:STAY]]
            if delta in moves:
                self.distance += -1 if self._bits[moves.index(delta)] else 1
            else:  # moved by more than one cell (a robot's pose): the history no longer compares
                self.history.clear()
        self._cell = cell
        self._bits = tuple(bool(b) for b in np.asarray(fov, dtype=bool)[2:6, FOV_RADIUS, FOV_RADIUS])
        self.history.append(self.distance)
        self.steps += 1
        # Livelock: the goal touched now and then does not count as progress (agents taking turns on adjacent
        # goals), only a distance never reached before does.
        if self.distance < self.best:
            self.best, self.stuck = self.distance, 0
        elif not self.on_goal:
            self.stuck += 1
        if self.detour_left > 0:
            self.detour_left -= 1
        step = self.plan.get(self.steps)
        if step is not None and step[0] != cell:
            self.plan.clear()  # off the plan: back to the policy's own preferences
        self.leading = (self.rescue_after > 0 and self.stuck >= self.rescue_after and not self.plan
                        and not self.detour_left)
        if self.leading:
            self.stuck = 0  # the next rescue waits another rescue_after steps, planned or not
            self.rescues += 1

    def planned_move(self) -> Cell | None:
        """Where a rescue plan takes the agent this step, if it is on one."""
        step = self.plan.get(self.steps)
        return step[1] if step is not None else None

    def adopt(self, path: Sequence[Cell], here: Cell) -> None:
        """Follow ``path`` from the next step on (this step the agent stays at ``here``)."""
        cells = [here, *path]
        self.plan = {self.steps + 1 + k: (cells[k], cells[k + 1]) for k in range(len(path))}

    def detour(self) -> None:
        """No plan came of a rescue: a seeded random order for ``rescue_steps`` steps instead."""
        self.detour_left = self.rescue_steps
        self.detours += 1

    @property
    def stalled(self) -> bool:
        return (self.stall_steps > 0 and not self.on_goal and len(self.history) > self.stall_steps
                and self.history[-1] >= self.history[0])

    @property
    def detouring(self) -> bool:
        """On a detour: for ``rescue_steps`` steps the agent ranks its moves in a seeded random order (seeded by
        agent and step, so every run of the same episode detours alike)."""
        return self.detour_left > 0

    def detour_order(self, candidates: tuple[Cell, ...]) -> tuple[Cell, ...]:
        order = list(candidates)
        random.Random(self.agent * 1_000_003 + self.steps).shuffle(order)
        return tuple(order)


# --- livelock rescue: a local plan made by one agent for the agents it sees --------------------------------


def _relative_distances(fov: np.ndarray, free: np.ndarray) -> dict[Cell, int]:
    """Distance to the agent's goal of each window cell it can reach inside the window, relative to its own cell,
    from the heuristic channels (a move along a set channel lowers the distance by one, any other raises it)."""
    r = FOV_RADIUS
    rel = {(r, r): 0}
    queue = deque([(r, r)])
    while queue:
        u = queue.popleft()
        for a, (dx, dy) in enumerate(ACTIONS.tolist()[:STAY]):
            w = (u[0] + dx, u[1] + dy)
            if 0 <= w[0] < free.shape[0] and 0 <= w[1] < free.shape[1] and free[w] and w not in rel:
                rel[w] = rel[u] + (-1 if fov[2 + a, u[0], u[1]] else 1)
                queue.append(w)
    return rel


def rescue_plan(leader: ShieldView, known: Mapping[int, ShieldView], fov_cells: Mapping[int, Cell],
                fov: np.ndarray, steps: int) -> tuple[list[int], dict[int, tuple[Cell, ...]]]:
    """The rescue leader's plan: LaCAM (``expert.solve``, an iteration budget) on its 9x9 field of view for the
    agents it knows there; agents it sees but does not know stand still as obstacles. Each agent heads for its
    goal if that lies in the window, else for the window cell nearest it (the leader by its own distance, the
    others by Manhattan distance). Returns (the agents planned for, each one's next ``steps`` cells; no paths when
    no plan was found)."""
    from dcc_core.planning.expert import SolverConfig, solve  # the planner only where a rescue runs

    r, (cx, cy) = FOV_RADIUS, leader.cell
    size = 2 * r + 1

    def local(c: Cell) -> Cell:
        return c[0] - cx + r, c[1] - cy + r

    def inside(c: Cell) -> bool:
        return _chebyshev(c, leader.cell) <= r

    free = np.zeros((size, size), dtype=bool)
    for fx in range(size):
        for fy in range(size):
            u = (cx + fx - r, cy + fy - r)
            free[fx, fy] = not fov[1, fx, fy] and (u == leader.goal or bool(fov[2:6, fx, fy].any()))
    free[r, r] = True
    participants = sorted(j for j, v in known.items() if inside(v.cell))
    for j in participants:
        free[local(known[j].cell)] = True
    for j, c in fov_cells.items():
        if j not in known and inside(c):
            free[local(c)] = False
    labels = ndimage.label(free)[0]
    rel = _relative_distances(fov, free)
    order = [leader.agent] + sorted((j for j in participants if j != leader.agent),
                                    key=lambda j: (-known[j].priority, j))
    cells = sorted(zip(*np.nonzero(free), strict=True))
    taken: set[Cell] = set()
    goals: dict[int, Cell] = {}
    for j in order:
        v = known[j]
        start = local(v.cell)
        if inside(v.goal):
            options = [local(v.goal)]
        elif j == leader.agent:
            options = sorted(rel, key=lambda c: (rel[c], c))
        else:
            target = local(v.goal)
            options = sorted(((int(x), int(y)) for x, y in cells), key=lambda c: (_manhattan(c, target), c))
        goal = next((c for c in [*options, start] if free[c] and labels[c] == labels[start] and c not in taken),
                    None)
        if goal is None:
            return participants, {}
        taken.add(goal)
        goals[j] = goal
    grid = (~free).astype(np.int64)
    starts = np.array([local(known[j].cell) for j in participants], dtype=np.int64)
    targets = np.array([goals[j] for j in participants], dtype=np.int64)
    try:
        plan = solve(grid, starts, targets, max_steps=4 * size, time_limit_s=float("inf"),
                     config=SolverConfig(max_iterations=RESCUE_ITERATIONS))
    except ValueError:
        plan = None
    if plan is None or len(plan) < 2:
        return participants, {}
    return participants, {j: tuple((int(x) + cx - r, int(y) + cy - r) for x, y in plan[1:steps + 1, k].tolist())
                          for k, j in enumerate(participants)}


# --- one agent's rounds ---------------------------------------------------------------------------------


@dataclass
class RoundStats:
    """Messages of one step (all agents)."""

    messages: int = 0
    bytes: int = 0
    rounds: int = 0  # rounds until the last agent's move was settled (announce + intent + commit depth)


_VIEW = struct.Struct("<Hiidii?B")  # agent, cell, priority, goal, leading, number of candidates
_CELL = struct.Struct("<ii")
_COMMIT = struct.Struct("<?iiB")  # moves, cell, depth


def kind_of(payload: Payload) -> Kind:
    if isinstance(payload, tuple):
        return Kind.ANNOUNCE
    return {Intent: Kind.INTENT, Commit: Kind.COMMIT, Plan: Kind.PLAN}[type(payload)]


def encode_payload(payload: Payload) -> bytes:
    """A payload's bytes (the ``data`` of ``dcc_msgs/ShieldMessage``)."""
    if isinstance(payload, Intent):
        return _CELL.pack(*payload.cell)
    if isinstance(payload, Commit):
        cell = payload.cell if payload.cell is not None else (0, 0)
        return _COMMIT.pack(payload.cell is not None, *cell, payload.depth)
    if isinstance(payload, Plan):
        return struct.pack("<B", len(payload.path)) + b"".join(_CELL.pack(*c) for c in payload.path)
    parts = [struct.pack("<B", len(payload))]
    for v in payload:
        parts.append(_VIEW.pack(v.agent, *v.cell, v.priority, *v.goal, v.leading, len(v.candidates)))
        parts += [_CELL.pack(*c) for c in v.candidates]
        parts.append(struct.pack(f"<B{len(v.neighbours)}H", len(v.neighbours), *v.neighbours))
    return b"".join(parts)


def decode_payload(kind: int, data: bytes) -> Payload:
    """The inverse of ``encode_payload``; ValueError on bytes that are not a payload of that kind."""
    try:
        if kind == Kind.INTENT:
            if len(data) != _CELL.size:
                raise ValueError(f"an intent is {_CELL.size} bytes, got {len(data)}")
            return Intent(_CELL.unpack(data))
        if kind == Kind.COMMIT:
            if len(data) != _COMMIT.size:
                raise ValueError(f"a commit is {_COMMIT.size} bytes, got {len(data)}")
            moves, x, y, depth = _COMMIT.unpack(data)
            return Commit((x, y) if moves else None, depth)
        if kind == Kind.PLAN:
            (count,) = struct.unpack_from("<B", data)
            if len(data) != 1 + count * _CELL.size:
                raise ValueError(f"a plan of {count} cells is {1 + count * _CELL.size} bytes, got {len(data)}")
            path = tuple(_CELL.unpack_from(data, 1 + k * _CELL.size) for k in range(count))
            if any(_manhattan(a, b) > 1 for a, b in zip(path, path[1:], strict=False)):
                raise ValueError("a plan's cells are not one move apart")
            return Plan(path)
        if kind != Kind.ANNOUNCE:
            raise ValueError(f"unknown kind {kind}")
        (count,), pos, views = struct.unpack_from("<B", data), 1, []
        for _ in range(count):
            agent, x, y, priority, gx, gy, leading, nc = _VIEW.unpack_from(data, pos)
            pos += _VIEW.size
            if not 1 <= nc <= NUM_ACTIONS or not np.isfinite(priority):
                raise ValueError(f"view of agent {agent}: {nc} candidates, priority {priority}")
            cands = tuple(_CELL.unpack_from(data, pos + k * _CELL.size) for k in range(nc))
            pos += nc * _CELL.size
            (nn,) = struct.unpack_from("<B", data, pos)
            nbs = struct.unpack_from(f"<{nn}H", data, pos + 1)
            pos += 1 + 2 * nn
            if any(_manhattan(c, (x, y)) > 1 for c in cands):
                raise ValueError(f"view of agent {agent}: a candidate is not a neighbouring cell")
            views.append(ShieldView(agent, (x, y), priority, cands, tuple(nbs), (gx, gy), leading))
        if pos != len(data):
            raise ValueError(f"{len(data) - pos} bytes after the views")
        return tuple(views)
    except struct.error as err:
        raise ValueError(f"truncated shield payload: {err}") from None


def payload_size(payload: Payload) -> int:
    """Bytes of a payload on the wire (its ``data``; the message's header and ids come on top)."""
    return len(encode_payload(payload))


@dataclass
class ShieldAgent:
    """One agent's distributed-shield state machine for one step.

    ``fov_cells``: every agent in the field of view and its cell (from the observation). ``view``: this
    agent's own announcement. The driver calls ``outbox(round)`` for what to send in that round, ``receive``
    for each message that arrives, and ``end_round(round)`` once a round's messages are in (or its wait ran
    out); commits go out from ``commits_due()`` as soon as they are made. ``move`` is the final cell.
    """

    view: ShieldView
    fov_cells: Mapping[int, Cell]
    flood_rounds: int = DEFAULT_FLOOD_ROUNDS
    commit_depth: int = DEFAULT_COMMIT_DEPTH
    pinned: bool = False
    lost: frozenset[int] = frozenset()  # agents nobody waits for (declared lost: they stand still)
    known: dict[int, ShieldView] = field(default_factory=dict)
    fresh: list[ShieldView] = field(default_factory=list)  # views learnt in the last announce round
    learnt: list[ShieldView] = field(default_factory=list)  # views learnt in the current announce round
    ended: int = 0  # the last announce or intent round that is over
    intents: dict[int, Cell] = field(default_factory=dict)
    intent: Cell | None = None
    commit: Commit | None = None  # this agent's, once made
    occupant_commit: Commit | None = None
    waiters: set[int] = field(default_factory=set)  # agents that intend our cell: they wait for our commit
    heard: dict[int, set[int]] = field(default_factory=dict)  # round -> senders heard
    commit_round: int = 0  # the round this agent's commit goes out in
    sent_messages: int = 0
    sent_bytes: int = 0
    last_round: int = 0  # the last round this agent sent a message in
    memory: ShieldMemory | None = None  # the agent's own, for rescue plans
    fov: np.ndarray | None = None  # its observation: the map a rescue leader plans on
    rescue_steps: int = 16
    leaders: set[int] = field(default_factory=set)  # known rescue leaders whose field of view holds this agent
    plans_out: dict[int, Plan] = field(default_factory=dict)  # a leader's plan for each agent it planned for
    plan_in: dict[int, Plan] = field(default_factory=dict)  # leader -> its plan for this agent
    _sent_commit: bool = False

    def __post_init__(self) -> None:
        self.known[self.view.agent] = self.view
        self.fresh = [self.view]
        for j in self.lost:  # a lost agent stands still: its intent is its cell
            if j in self.fov_cells:
                self.intents[j] = self.fov_cells[j]

    @property
    def agent(self) -> int:
        return self.view.agent

    @property
    def peers(self) -> tuple[int, ...]:
        """The agents this one exchanges announce and intent messages with (distance 2, not lost)."""
        return tuple(j for j in self.view.neighbours if j not in self.lost)

    @property
    def intent_round(self) -> int:
        return self.flood_rounds + 1

    def expected(self, rnd: int) -> set[int]:
        """Who this agent waits to hear from in round ``rnd`` (announce and intent rounds; in the intent round
        also the plans of the rescue leaders it knows of)."""
        if rnd > self.intent_round:
            return set()
        waiting = set(self.peers) - self.heard.get(rnd, set())
        return waiting | (self.leaders - set(self.plan_in)) if rnd == self.intent_round else waiting

    def outbox(self, rnd: int) -> list[tuple[int, Payload]]:
        if self.pinned or not self.peers:
            return []
        if rnd <= self.flood_rounds:
            return [(j, tuple(v for v in self.fresh if v.agent != j)) for j in self.peers]
        if rnd == self.intent_round and self.intent is not None:
            return [(j, Intent(self.intent)) for j in self.peers] + sorted(self.plans_out.items())
        return []

    def receive(self, rnd: int, sender: int, payload: Payload) -> bool:
        """Take one message; False when it is dropped (duplicate, not a peer, wrong round or kind)."""
        if isinstance(payload, Plan):
            if rnd != self.intent_round or rnd <= self.ended or sender not in self.leaders or sender in self.plan_in:
                return False
            self.plan_in[sender] = payload
            return True
        if sender not in self.peers or self.pinned:
            return False
        if rnd <= self.intent_round:
            if rnd <= self.ended:
                return False  # late: that round is over
            heard = self.heard.setdefault(rnd, set())
            if sender in heard:
                return False
            if rnd <= self.flood_rounds and isinstance(payload, tuple):
                heard.add(sender)
                for v in payload:
                    if v.agent not in self.known:
                        self.known[v.agent] = v
                        self.learnt.append(v)
                return True
            if rnd == self.intent_round and isinstance(payload, Intent) and self.intent is not None:
                heard.add(sender)
                self.intents[sender] = payload.cell
                if payload.cell == self.view.cell and sender != self.agent:
                    self.waiters.add(sender)
                return True
            return False
        if isinstance(payload, Commit) and self.commit is None and self.intent is not None:
            occupant = self._occupant(self.intent)
            if sender == occupant and self.occupant_commit is None:
                self.occupant_commit = payload
                self._settle(rnd + 1)
                return True
        return False

    def end_round(self, rnd: int) -> None:
        """A round is over (all its messages in, or its wait ran out)."""
        self.ended = max(self.ended, rnd)
        if rnd <= self.flood_rounds:
            self.fresh, self.learnt = self.learnt, []
            if rnd == self.flood_rounds:
                self._plan()
        elif rnd == self.intent_round:
            self._settle(rnd + 1)

    def give_up(self) -> None:
        """The commit wait ran out (or the rounds did): stay."""
        if self.commit is None:
            self.commit = Commit(None)

    def commits_due(self) -> list[tuple[int, Commit]]:
        """This agent's commit, once made, for every agent that intends its cell (sent once, in
        ``commit_round``)."""
        if self.commit is None or self._sent_commit:
            return []
        self._sent_commit = True
        return [(j, self.commit) for j in sorted(self.waiters) if j not in self.lost]

    def count_sent(self, rnd: int, payload: Payload) -> int:
        """Account for one message sent in round ``rnd``; its data's size."""
        size = payload_size(payload)
        self.sent_messages += 1
        self.sent_bytes += size
        self.last_round = max(self.last_round, rnd)
        return size

    @property
    def move(self) -> Cell:
        return self.commit.cell if self.commit is not None and self.commit.cell is not None else self.view.cell

    @property
    def settled(self) -> bool:
        return self.commit is not None

    # --- internals ---
    def _occupant(self, cell: Cell) -> int:
        for j, c in self.fov_cells.items():
            if c == cell and j != self.agent:
                return j
        return -1

    def _plan(self) -> None:
        if self.pinned:
            self.intent = self.view.cell
            return
        fixed = [(j, c) for j, c in self.fov_cells.items() if j not in self.known]
        self.intent = local_cs_pibt(self.known, fixed)[self.agent]
        self.leaders = {j for j, v in self.known.items() if v.leading and j != self.agent
                        and _chebyshev(v.cell, self.view.cell) <= FOV_RADIUS}
        if self.view.leading and self.fov is not None:
            participants, paths = rescue_plan(self.view, self.known, self.fov_cells, self.fov, self.rescue_steps)
            self.plans_out = {j: Plan(paths.get(j, ())) for j in participants if j != self.agent}
            self._own_plan = paths.get(self.agent, ())

    def _settle(self, rnd: int) -> None:
        """Commit when what has arrived allows it (in round ``rnd``); stay when it never can."""
        if self.commit is not None or self.intent is None or self.ended < self.intent_round:
            return
        self.commit_round = rnd
        u, v = self.intent, self.view.cell
        if self._freeze_for_a_plan():
            self.commit = Commit(None)  # a rescue plan starts next step from where everybody stands now
            return
        if self.pinned or u == v:
            self.commit = Commit(None)
            return
        # Every other agent that could claim u (within distance 1 of it: all our distance-2 peers) must have
        # sent an intent; where plans disagree and another intends u too, the higher priority keeps it (both
        # know both priorities from the first announce round; an unknown one counts as higher).
        for j, c in self.fov_cells.items():
            if j == self.agent or _manhattan(c, u) > 1:
                continue
            if j not in self.intents or (self.intents[j] == u and (c == u or not self._outranks(j))):
                self.commit = Commit(None)
                return
        k = self._occupant(u)
        if k < 0:
            self.commit = Commit(u, 1)
            return
        if self._in_cycle(k):
            self.commit = Commit(None)
            return
        got = self.occupant_commit
        if got is None:
            return  # wait for the occupant
        if got.cell is None or got.cell == v or got.depth + 1 > self.commit_depth:
            self.commit = Commit(None)
        else:
            self.commit = Commit(u, got.depth + 1)

    def _freeze_for_a_plan(self) -> bool:
        """A rescue leader, or an agent a leader planned for: adopt the plan (from the next step) and stay."""
        if self.view.leading:
            path = getattr(self, "_own_plan", ())
        else:
            ranked = sorted(self.plan_in, key=lambda j: (-self.known[j].priority, j))
            path = next((self.plan_in[j].path for j in ranked if self.plan_in[j].path), ())
        if self.memory is not None:
            if path:
                self.memory.adopt(path, self.view.cell)
            elif self.view.leading:
                self.memory.detour()
        return bool(path) or self.view.leading

    def _outranks(self, j: int) -> bool:
        other = self.known.get(j)
        return other is not None and (self.view.priority, -self.agent) > (other.priority, -j)

    def _in_cycle(self, k: int) -> bool:
        """The intents known lead from our target's occupant back to us: a rotation, which never commits."""
        seen = {self.agent}
        while k >= 0 and k not in seen:
            seen.add(k)
            nxt = self.intents.get(k)
            if nxt is None or nxt == self.fov_cells.get(k):
                return False
            k = self._occupant(nxt)
        return k == self.agent


# --- all agents in one process ----------------------------------------------------------------------------

# A fault decides the fate of one message: (round, sender, receiver) -> "deliver", "drop", "duplicate" or
# "delay" (arrives one round late: too late for an announce or intent round, a round later for a commit).
Fault = Callable[[int, int, int], str]


def run_rounds(agents: Mapping[int, ShieldAgent], fault: Fault | None = None) -> RoundStats:
    """Play one step's rounds for every agent in one process. Deterministic for a given ``fault``.

    Announce and intent rounds are synchronous (a round ends when its messages are in); commits travel one
    hop per round, for as many rounds as the longest commit chain allows."""
    stats = RoundStats()
    if not agents:
        return stats
    intent_round = max(a.intent_round for a in agents.values())
    last = intent_round + max(a.commit_depth for a in agents.values()) + 1
    delayed: list[tuple[int, int, int, Payload]] = []
    for rnd in range(1, last + 1):
        inbox, delayed_next = [], []
        for i, a in agents.items():
            items = a.outbox(rnd) if rnd <= intent_round else a.commits_due()
            for receiver, payload in items:
                stats.messages += 1
                stats.bytes += a.count_sent(rnd, payload)
                stats.rounds = max(stats.rounds, rnd)
                fate = fault(rnd, i, receiver) if fault is not None else "deliver"
                if fate == "drop" or receiver not in agents:
                    continue
                target = delayed_next if fate == "delay" else inbox
                target.extend([(receiver, i, rnd, payload)] * (2 if fate == "duplicate" else 1))
        for receiver, sender, sent_in, payload in delayed + inbox:
            agents[receiver].receive(sent_in, sender, payload)
        delayed = delayed_next
        if rnd <= intent_round:
            for a in agents.values():
                a.end_round(rnd)
        elif not inbox and not delayed:
            break  # no commit arrived, so none can be made any more
    for a in agents.values():
        a.give_up()
    return stats


# --- one episode, as dcc-eval runs it ---------------------------------------------------------------------


def conflict_neighbours(positions: np.ndarray) -> list[tuple[int, ...]]:
    """For each agent: the agents within Manhattan distance 2, ascending."""
    positions = np.asarray(positions, dtype=np.int64)
    d = np.abs(positions[None, :, :] - positions[:, None, :]).sum(axis=2)
    np.fill_diagonal(d, CONFLICT_RADIUS + 1)
    return [tuple(np.flatnonzero(row <= CONFLICT_RADIUS).tolist()) for row in d]


def fov_cells_of(positions: np.ndarray) -> list[dict[int, Cell]]:
    """For each agent: every agent in its field of view (Chebyshev radius 4) and its cell, itself included."""
    positions = np.asarray(positions, dtype=np.int64)
    cheb = np.abs(positions[None, :, :] - positions[:, None, :]).max(axis=2)
    cells = [tuple(map(int, p)) for p in positions]
    return [{int(j): cells[j] for j in np.flatnonzero(row <= FOV_RADIUS)} for row in cheb]


class DistributedShield:
    """The distributed shield along one episode, all agents in one process (``dcc-eval --shield distributed``).

    Each agent's memory is its own (``ShieldMemory``), fed only its own observation; the step's rounds run
    through ``run_rounds``, optionally with a message fault. Counts: ``changed`` (actions changed),
    ``messages``, ``bytes``, ``rounds`` (per step), ``conflicts`` (audited: must stay 0).
    """

    def __init__(self, goals: np.ndarray, stall_steps: int, flood_rounds: int = DEFAULT_FLOOD_ROUNDS,
                 commit_depth: int = DEFAULT_COMMIT_DEPTH, fault: Fault | None = None,
                 message_loss: float = 0.0, seed: int = 0, rescue_after: int = 0, rescue_steps: int = 1) -> None:
        if flood_rounds < 1 or commit_depth < 1:
            raise ValueError(f"shield flood rounds and commit depth must be >= 1, got {flood_rounds} and "
                             f"{commit_depth}")
        self.goals = np.asarray(goals, dtype=np.int64)
        self.memories = [ShieldMemory(i, stall_steps, rescue_after, rescue_steps) for i in range(len(self.goals))]
        self.flood_rounds = flood_rounds
        self.commit_depth = commit_depth
        if fault is None and message_loss > 0.0:
            rng = np.random.default_rng(seed)

            def fault(_round: int, _sender: int, _receiver: int) -> str:
                return "drop" if rng.random() < message_loss else "deliver"

        self.fault = fault
        self.changed = 0
        self.rescued_steps = 0  # steps a central plan decided: none, ever
        self.step_stats: list[RoundStats] = []

    @property
    def local_plans(self) -> int:
        return sum(m.rescues for m in self.memories)

    @property
    def planned_agent_steps(self) -> int:
        return sum(m.planned_steps for m in self.memories)

    def retarget(self, goals: np.ndarray, dist: np.ndarray | None, changed: np.ndarray) -> None:
        """Lifelong: the agents in ``changed`` have new goals; their memories restart (``ShieldMemory.retarget``)."""
        self.goals = np.asarray(goals, dtype=np.int64).copy()
        for i in np.flatnonzero(changed).tolist():
            self.memories[i].retarget()

    def __call__(self, positions: np.ndarray, q_values: np.ndarray, proposed: np.ndarray | None = None,
                 pinned: np.ndarray | None = None, fov: np.ndarray | None = None) -> np.ndarray:
        if fov is None:
            raise ValueError("the distributed shield needs every agent's field of view")
        positions = np.asarray(positions, dtype=np.int64)
        n = len(positions)
        q = np.asarray(q_values, dtype=np.float64).reshape(n, NUM_ACTIONS)
        pinned = np.zeros(n, dtype=bool) if pinned is None else np.asarray(pinned, dtype=bool)
        neighbours = conflict_neighbours(positions)
        fovs = fov_cells_of(positions)
        agents = {}
        for i in range(n):
            cell, goal = tuple(map(int, positions[i])), tuple(map(int, self.goals[i]))
            agents[i] = make_agent(self.memories[i], cell, goal, fov[i], q[i], neighbours[i], fovs[i],
                                   bool(pinned[i]), self.flood_rounds, self.commit_depth,
                                   frozenset(np.flatnonzero(pinned).tolist()))
        stats = run_rounds(agents, self.fault)
        self.step_stats.append(stats)
        actions = np.array([step_action(agents[i].view.cell, agents[i].move) for i in range(n)], dtype=np.int64)
        if proposed is not None:
            self.changed += int((actions != np.asarray(proposed)).sum())
        return actions


def make_agent(memory: ShieldMemory, cell: Cell, goal: Cell, fov: np.ndarray, q: np.ndarray | None,
               neighbours: Sequence[int], fov_cells: Mapping[int, Cell], pinned: bool, flood_rounds: int,
               commit_depth: int, lost: frozenset[int] = frozenset()) -> ShieldAgent:
    """One agent's step: update its memory with the observation, build its view and its state machine."""
    memory.observe(cell, goal, fov)
    candidates = (cell,) if pinned else candidate_cells(cell, goal, fov, q, memory.stalled)
    assert memory.priority is not None
    priority = memory.priority
    planned = memory.planned_move()
    if pinned:
        memory.plan.clear()
    elif planned is not None and planned in candidates:
        candidates = (planned, *(c for c in candidates if c != planned))
        priority += PLAN_PRIORITY  # on a rescue plan: it goes first, others are pushed out of its way
        memory.planned_steps += 1
    elif memory.detouring:
        candidates = memory.detour_order(candidates)
    leading = memory.leading and not pinned
    view = ShieldView(memory.agent, cell, priority, candidates, tuple(sorted(neighbours)), goal, leading)
    return ShieldAgent(view, dict(fov_cells), flood_rounds, commit_depth, pinned,
                       frozenset(lost) - {memory.agent}, memory=memory, fov=np.asarray(fov, dtype=bool),
                       rescue_steps=memory.rescue_steps)


def step_action(cell: Cell, nxt: Cell) -> int:
    """The action that takes ``cell`` to the neighbouring (or same) cell ``nxt``."""
    delta = [nxt[0] - cell[0], nxt[1] - cell[1]]
    return int(ACTIONS.tolist().index(delta))

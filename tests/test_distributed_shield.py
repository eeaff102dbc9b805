"""Tests of dcc_core.planning.distributed_shield: the agents' own rounds (announce, intent, commit) in one process.

Properties over random instances and random message faults per (round, sender, receiver): no vertex or swap
conflict ever; every message dropped makes every agent with a neighbour stay; the same faults give the same moves;
where an agent's part of the conflict graph is small the joint move equals the central CS-PIBT's. Hand-built
standoffs as in tests/test_shield.py, now without any central step."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dcc_core import evaluate
from dcc_core.data.instances import random_instance
from dcc_core.planning.distributed_shield import (
    Commit,
    DistributedShield,
    Intent,
    Kind,
    Plan,
    ShieldAgent,
    ShieldView,
    candidate_cells,
    conflict_neighbours,
    decode_payload,
    encode_payload,
    fov_cells_of,
    run_rounds,
    step_action,
)
from dcc_core.planning.shield import ShieldConfig, cs_pibt
from dcc_core.world.grid import distance_maps
from dcc_core.world.mapf import MAPFWorld, resolve_moves

from .test_shield import corridor_with_pocket, greedy_q


def step_agents(grid: np.ndarray, positions: np.ndarray, goals: np.ndarray, q: np.ndarray, priorities: np.ndarray,
                flood_rounds: int = 2) -> dict[int, ShieldAgent]:
    """Every agent's state machine for one step, from the world's own observations."""
    world = MAPFWorld(grid, positions, goals)
    obs, _ = world.observe()
    neighbours, fovs = conflict_neighbours(positions), fov_cells_of(positions)
    agents = {}
    for i in range(len(positions)):
        cell, goal = tuple(map(int, positions[i])), tuple(map(int, goals[i]))
        view = ShieldView(i, cell, float(priorities[i]), candidate_cells(cell, goal, obs[i], q[i]), neighbours[i])
        agents[i] = ShieldAgent(view, fovs[i], flood_rounds=flood_rounds)
    return agents


def moves_of(agents: dict[int, ShieldAgent]) -> np.ndarray:
    return np.array([step_action(a.view.cell, a.move) for _, a in sorted(agents.items())], dtype=np.int64)


def random_state(seed: int, size: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    n = min(n, size * size // 5)  # room for every start and goal on a map of density 0.3
    rng = np.random.default_rng(seed)
    grid, starts, goals = random_instance(rng, size, n, 0.3)
    q = rng.normal(size=(n, 5))
    priorities = rng.random(n) + rng.integers(0, 4, n)
    return grid, starts, goals, q, priorities


def assert_legal(grid: np.ndarray, positions: np.ndarray, actions: np.ndarray) -> None:
    new, collided = resolve_moves(grid, positions, actions)
    assert not collided.any(), f"agents {np.flatnonzero(collided).tolist()} conflict"
    assert len({tuple(c) for c in new.tolist()}) == len(new)


def random_fault(seed: int, p_drop: float, p_dup: float, p_delay: float) -> Callable[[int, int, int], str]:
    """A fault per (round, sender, receiver), the same for the same triple whatever the call order."""
    def fault(rnd: int, sender: int, receiver: int) -> str:
        r = np.random.default_rng([seed, rnd, sender, receiver]).random()
        if r < p_drop:
            return "drop"
        if r < p_drop + p_dup:
            return "duplicate"
        return "delay" if r < p_drop + p_dup + p_delay else "deliver"
    return fault


@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=st.integers(0, 10_000), size=st.sampled_from([8, 10, 14]), n=st.integers(2, 28),
       p_drop=st.sampled_from([0.0, 0.1, 0.3, 0.7]), p_dup=st.sampled_from([0.0, 0.2]),
       p_delay=st.sampled_from([0.0, 0.2]))
def test_no_fault_pattern_ever_makes_a_conflict(seed: int, size: int, n: int, p_drop: float, p_dup: float,
                                                p_delay: float) -> None:
    grid, starts, goals, q, priorities = random_state(seed, size, n)
    agents = step_agents(grid, starts, goals, q, priorities)
    run_rounds(agents, random_fault(seed, p_drop, p_dup, p_delay))
    assert_legal(grid, starts, moves_of(agents))


@settings(max_examples=30, deadline=None, derandomize=True)
@given(seed=st.integers(0, 10_000), n=st.integers(2, 24))
def test_dropping_every_message_makes_every_agent_stay_that_needs_one(seed: int, n: int) -> None:
    """With every message lost an agent still moves into a free cell that no other agent could claim (no message
    is needed for that); every other agent stays."""
    grid, starts, goals, q, priorities = random_state(seed, 10, n)
    agents = step_agents(grid, starts, goals, q, priorities)
    run_rounds(agents, lambda *_: "drop")
    cells = {a.view.cell for a in agents.values()}
    for a in agents.values():
        if a.move != a.view.cell:
            assert a.move not in cells
            assert all(abs(b.view.cell[0] - a.move[0]) + abs(b.view.cell[1] - a.move[1]) > 1
                       for b in agents.values() if b is not a)


@settings(max_examples=30, deadline=None, derandomize=True)
@given(seed=st.integers(0, 10_000), n=st.integers(2, 24))
def test_the_same_faults_give_the_same_moves(seed: int, n: int) -> None:
    grid, starts, goals, q, priorities = random_state(seed, 10, n)
    runs = []
    for _ in range(2):
        agents = step_agents(grid, starts, goals, q, priorities)
        stats = run_rounds(agents, random_fault(seed, 0.2, 0.1, 0.1))
        runs.append((moves_of(agents).tolist(), stats))
    assert runs[0] == runs[1]


def components(neighbours: list[tuple[int, ...]]) -> list[int]:
    label = [-1] * len(neighbours)
    for s in range(len(neighbours)):
        if label[s] < 0:
            label[s], stack = s, [s]
            while stack:
                for j in neighbours[stack.pop()]:
                    if label[j] < 0:
                        label[j] = s
                        stack.append(j)
    return label


def test_the_joint_move_equals_central_cs_pibt_where_push_chains_stay_apart() -> None:
    """Where an agent's connected part of the conflict graph has at most 3 agents (always known whole after two
    announce rounds) its move is exactly CS-PIBT's over all agents; elsewhere they agree almost always (measured
    over the same 300 states: 99.9 % of all agents' moves)."""
    agree = total = 0
    for seed in range(300):
        rng = np.random.default_rng(seed)
        size = int(rng.choice([10, 14, 20]))
        grid, starts, goals, q, priorities = random_state(seed, size, int(rng.integers(4, 40)))
        central = cs_pibt(grid, starts, goals, q, priorities)
        agents = step_agents(grid, starts, goals, q, priorities)
        run_rounds(agents)
        moves = moves_of(agents)
        label = components(conflict_neighbours(starts))
        sizes = np.bincount(label, minlength=len(label))
        small = sizes[label] <= 3
        assert moves[small].tolist() == central[small].tolist()
        agree += int((moves == central).sum())
        total += len(moves)
    assert agree / total >= 0.99


def rollout(grid: np.ndarray, starts: np.ndarray, goals: np.ndarray, shield: DistributedShield | None,
            steps: int = 60) -> tuple[bool, int]:
    """The stubborn greedy policy of tests/test_shield.py, every step through the distributed shield."""
    dist = distance_maps(grid, goals)
    world = MAPFWorld(grid, starts, goals, max_steps=steps)
    while not world.done and world.t < steps:
        q = greedy_q(grid, dist, world.positions)
        actions = q.argmax(axis=1)
        if shield is not None:
            actions = shield(world.positions, q, actions, fov=world.observe()[0])
            assert_legal(grid, world.positions, actions)
        world.step(actions)
    return world.done, world.t


def test_head_on_corridor_passes_through_the_pocket() -> None:
    grid = corridor_with_pocket()
    starts, goals = np.array([[1, 0], [1, 6]]), np.array([[1, 6], [1, 0]])
    assert rollout(grid, starts, goals, None) == (False, 60)
    # The stall rule's distance order alone does not do it here (it has no swap technique, unlike the central
    # shield's PIBT): the rescue does.
    assert not rollout(grid, starts, goals, DistributedShield(goals, stall_steps=4))[0]
    solved, steps = rollout(grid, starts, goals, DistributedShield(goals, stall_steps=4, rescue_after=8,
                                                                    rescue_steps=16))
    assert solved and steps <= 40


def test_goal_parked_agent_in_the_way_is_pushed_aside_and_returns() -> None:
    grid = corridor_with_pocket()
    starts, goals = np.array([[1, 0], [1, 3]]), np.array([[1, 6], [1, 3]])
    assert rollout(grid, starts, goals, None) == (False, 60)
    solved, steps = rollout(grid, starts, goals, DistributedShield(goals, stall_steps=8))
    assert solved and steps <= 12


def test_a_local_plan_ends_the_livelock_that_the_central_shield_needs_its_planner_for() -> None:
    """Without the stall rule the corridor pair pushes each other back and forth for ever (the central shield
    needs its LaCAM rescue there); here an agent that has not come closer for R steps leads a rescue: it plans for
    the agents in its field of view, they all stay one step, then follow the plan. No central planner."""
    grid = corridor_with_pocket()
    starts, goals = np.array([[1, 0], [1, 6]]), np.array([[1, 6], [1, 0]])
    assert not rollout(grid, starts, goals, DistributedShield(goals, stall_steps=0), steps=120)[0]
    shield = DistributedShield(goals, stall_steps=0, rescue_after=6, rescue_steps=16)
    solved, steps = rollout(grid, starts, goals, shield, steps=120)
    assert solved and steps <= 30
    assert sum(m.rescues for m in shield.memories) >= 1 and sum(m.planned_steps for m in shield.memories) > 0


def dead_end_with_open_mouth() -> np.ndarray:
    """A 3x3 open area (columns 0-2) and a dead-end corridor along row 1 to its right (columns 3-6)."""
    grid = np.ones((3, 7), dtype=np.int64)
    grid[:, :3] = 0
    grid[1, :] = 0
    return grid


def test_adjacent_goals_in_a_dead_end_the_agent_outside_gets_in() -> None:
    """Agents taking turns on adjacent goals: agent 0 stands on its goal inside a dead end, agent 1's goal lies
    behind it. Pushing only swaps them round (agent 0 pushed onto agent 1's goal, then stuck behind it); the
    rescue lets agent 0 out, agent 1 in, agent 0 back."""
    grid = dead_end_with_open_mouth()
    starts, goals = np.array([[1, 5], [0, 0]]), np.array([[1, 5], [1, 6]])
    assert rollout(grid, starts, goals, None, steps=120)[0] is False
    assert rollout(grid, starts, goals, DistributedShield(goals, stall_steps=8), steps=120)[0] is False
    shield = DistributedShield(goals, stall_steps=8, rescue_after=12, rescue_steps=16)
    solved, steps = rollout(grid, starts, goals, shield, steps=120)
    assert solved and sum(m.rescues for m in shield.memories) >= 1


def test_a_ring_of_four_freezes_for_the_step() -> None:
    """A rotation (four agents around a 2x2 block, each into the next one's cell) never commits: each waits for
    the next. It is legal in the world and CS-PIBT keeps it; here all four stay (docs/shield.md)."""
    grid = np.ones((4, 4), dtype=np.int64)
    grid[1:3, 1:3] = 0
    ring = np.array([[1, 1], [1, 2], [2, 2], [2, 1]])
    goals = np.roll(ring, -1, axis=0)
    q = greedy_q(grid, distance_maps(grid, goals), ring)
    agents = step_agents(grid, ring, goals, q, np.arange(4, dtype=float))
    assert [a.intent for _, a in sorted(agents.items())] == [None] * 4  # before the rounds
    run_rounds(agents)
    assert [a.intent for _, a in sorted(agents.items())] == [tuple(g) for g in goals.tolist()]
    assert moves_of(agents).tolist() == [4, 4, 4, 4]


def test_a_lost_neighbour_is_never_entered_and_nobody_waits_for_it() -> None:
    grid = corridor_with_pocket()
    positions, goals = np.array([[1, 2], [1, 3]]), np.array([[1, 6], [1, 0]])
    q = greedy_q(grid, distance_maps(grid, goals), positions)
    world = MAPFWorld(grid, positions, goals)
    obs, _ = world.observe()
    fovs = fov_cells_of(positions)
    view = ShieldView(0, (1, 2), 5.0, candidate_cells((1, 2), (1, 6), obs[0], q[0]), (1,))
    agent = ShieldAgent(view, fovs[0], lost=frozenset({1}))
    stats = run_rounds({0: agent})
    assert agent.peers == () and stats.messages == 0
    assert agent.move != (1, 3)  # the lost agent's cell


def test_payloads_round_trip_and_bad_bytes_are_refused() -> None:
    view = ShieldView(7, (3, 4), 12.25, ((2, 4), (3, 4), (3, 5)), (1, 9, 300))
    leader = ShieldView(8, (3, 5), 1e6 + 3.5, ((3, 5),), (7,), (20, 21), True)
    for kind, payload in ((Kind.ANNOUNCE, (view, leader)), (Kind.ANNOUNCE, ()), (Kind.INTENT, Intent((3, 5))),
                          (Kind.COMMIT, Commit((3, 5), 4)), (Kind.COMMIT, Commit(None)),
                          (Kind.PLAN, Plan(((3, 5), (3, 6), (3, 6)))), (Kind.PLAN, Plan(()))):
        assert decode_payload(kind, encode_payload(payload)) == payload
    good = encode_payload((view,))
    for kind, data in ((Kind.ANNOUNCE, good[:-1]), (Kind.ANNOUNCE, good + b"\x00"), (Kind.INTENT, b"\x00" * 3),
                       (Kind.COMMIT, b""), (9, b"")):
        with pytest.raises(ValueError):
            decode_payload(kind, data)
    far = ShieldView(1, (0, 0), 1.0, ((5, 5),), ())  # a candidate that is not a neighbouring cell
    with pytest.raises(ValueError, match="neighbouring"):
        decode_payload(Kind.ANNOUNCE, encode_payload((far,)))
    with pytest.raises(ValueError, match="one move apart"):
        decode_payload(Kind.PLAN, encode_payload(Plan(((0, 0), (2, 0)))))


def test_dcc_eval_with_the_distributed_shield_reports_traffic_and_no_conflict(lively_policy) -> None:  # noqa: ANN001
    rng = np.random.default_rng(3)
    grid, starts, goals = random_instance(rng, 12, 10, 0.2)
    policy = evaluate.LearnedPolicy(str(lively_policy), None, "per-agent")
    result = evaluate.run_case(policy, 0, grid, starts, goals, record_trace=True, max_steps=30,
                               shield=ShieldConfig("distributed"))
    assert result.conflicts == 0 and result.shield_messages > 0 and result.shield_bytes > 0
    assert len(result.shield_rounds) == len(result.trace) and max(result.shield_rounds) >= 3
    for _, positions, applied, _, _, proposed in result.trace:
        assert proposed is not None
        assert_legal(grid, positions, applied)
    with pytest.raises(ValueError, match="Q values"):
        evaluate.run_case(evaluate.FollowPolicy(), 0, grid, starts, goals, shield=ShieldConfig("distributed"))


def test_the_shield_config_refuses_bad_distributed_settings() -> None:
    for bad in (dict(flood_rounds=0), dict(commit_depth=0), dict(message_loss=1.0), dict(message_loss=-0.1)):
        with pytest.raises(ValueError):
            ShieldConfig("distributed", **bad)


def test_agents_taking_turns_on_adjacent_goals_are_rescued_with_neighbours_only() -> None:
    """tests/test_shield_livelock.py's room (three agents; CS-PIBT sends two of them round their adjacent goals for
    ever): the distributed shield falls into the same pattern without a rescue, and its local form of the rule
    (an agent's goal visits do not count as progress) ends it with one local plan."""
    from .test_shield_livelock import GOALS, ROOM, STARTS, shortest_path_q

    def episode(rescue_after: int) -> tuple[bool, int, int]:
        world = MAPFWorld(ROOM, STARTS, GOALS, 256)
        shield = DistributedShield(GOALS, stall_steps=8, rescue_after=rescue_after, rescue_steps=16)
        while not world.done and world.t < 256:
            q = shortest_path_q(ROOM, world.goal_distances, world.positions)
            actions = shield(world.positions, q, q.argmax(axis=1), fov=world.observe()[0])
            assert not world.step(actions).collided.any()
        return world.done, world.t, shield.local_plans

    assert episode(0) == (False, 256, 0)
    done, steps, plans = episode(24)
    assert done and steps < 64 and plans >= 1

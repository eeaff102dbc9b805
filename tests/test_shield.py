"""Tests of dcc_core.planning.shield (CS-PIBT over the policy's Q values): hand-built standoffs that freeze the world's
own rule, and properties over random instances (no vertex or swap conflict, top choices kept wherever the others'
moves leave them free, legal proposals untouched, determinism)."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dcc_core import evaluate
from dcc_core.data.instances import random_instance
from dcc_core.planning.shield import CSPIBTShield, ShieldConfig, cs_pibt
from dcc_core.world.grid import ACTIONS, NUM_ACTIONS, STAY, distance_maps
from dcc_core.world.mapf import MAPFWorld, resolve_moves

from .conftest import BIN

RIGHT = 3

def greedy_q(grid: np.ndarray, dist: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """A stubborn policy's Q: minus the distance to goal after each action (staying a little worse than a move
    that keeps the distance); moves off the map or into obstacles are the worst. It never gives way by itself."""
    q = np.full((len(positions), NUM_ACTIONS), -1e6)
    for i, (x, y) in enumerate(positions.tolist()):
        for a, (dx, dy) in enumerate(ACTIONS.tolist()):
            u, w = x + dx, y + dy
            if 0 <= u < grid.shape[0] and 0 <= w < grid.shape[1] and grid[u, w] == 0:
                q[i, a] = -float(dist[i, u, w]) - (0.5 if a == STAY else 0.0)
    return q


def rollout(grid: np.ndarray, starts: np.ndarray, goals: np.ndarray, shield: CSPIBTShield | None,
            steps: int = 60) -> tuple[bool, int]:
    """(all agents on their goals, steps taken) under the stubborn policy; every shielded step is checked legal."""
    dist = distance_maps(grid, goals)
    positions = np.asarray(starts)
    for t in range(steps):
        if (positions == goals).all():
            return True, t
        q = greedy_q(grid, dist, positions)
        actions = q.argmax(axis=1) if shield is None else shield(positions, q)
        new, collided = resolve_moves(grid, positions, actions)
        if shield is not None:
            assert not collided.any(), f"step {t}: the shield's moves collided"
        positions = new
    return bool((positions == goals).all()), steps


def corridor_with_pocket() -> np.ndarray:
    """A 7-cell corridor (row 1) with one side pocket above its middle cell (0, 3)."""
    grid = np.ones((3, 7), dtype=np.int64)
    grid[1, :] = 0
    grid[0, 3] = 0
    return grid


def test_head_on_corridor_freezes_unshielded_and_passes_shielded() -> None:
    grid = corridor_with_pocket()
    starts, goals = np.array([[1, 0], [1, 6]]), np.array([[1, 6], [1, 0]])
    assert rollout(grid, starts, goals, None) == (False, 60)
    solved, steps = rollout(grid, starts, goals, CSPIBTShield(grid, goals, stall_steps=4))
    assert solved and steps <= 30


def test_goal_parked_agent_in_the_way_is_pushed_aside_and_returns() -> None:
    grid = corridor_with_pocket()
    starts, goals = np.array([[1, 0], [1, 3]]), np.array([[1, 6], [1, 3]])  # agent 1 parked on its goal
    assert rollout(grid, starts, goals, None) == (False, 60)
    shield = CSPIBTShield(grid, goals)
    solved, steps = rollout(grid, starts, goals, shield)
    # Through the pocket: 6 moves for agent 0, agent 1 out and back; never more than a few extra steps.
    assert solved and steps <= 10


def test_cycle_of_four_rotates_and_a_diagonal_standoff_resolves() -> None:
    grid = np.ones((4, 4), dtype=np.int64)
    grid[1:3, 1:3] = 0
    ring = np.array([[1, 1], [1, 2], [2, 2], [2, 1]])  # clockwise
    # Each agent's goal is the next cell clockwise: one rotation of four, legal in the world, kept as proposed.
    goals = np.roll(ring, -1, axis=0)
    q = greedy_q(grid, distance_maps(grid, goals), ring)
    actions = cs_pibt(grid, ring, goals, q, np.zeros(4))
    assert actions.tolist() == q.argmax(axis=1).tolist()
    new, collided = resolve_moves(grid, ring, actions)
    assert not collided.any() and (new == goals).all()
    # Goals at the opposite corners: the stubborn proposals are two swaps (the world undoes all four forever);
    # the shield turns them into rotations.
    goals = np.roll(ring, 2, axis=0)
    assert rollout(grid, ring, goals, None) == (False, 60)
    solved, steps = rollout(grid, ring, goals, CSPIBTShield(grid, goals))
    assert solved and steps <= 4


def test_the_stall_rule_is_what_breaks_the_corridor_livelock() -> None:
    """Q order alone (stall_steps=0) pushes the pair back and forth; PIBT's distance order after a stall ends it."""
    grid = corridor_with_pocket()
    starts, goals = np.array([[1, 0], [1, 6]]), np.array([[1, 6], [1, 0]])
    assert not rollout(grid, starts, goals, CSPIBTShield(grid, goals, stall_steps=0))[0]
    assert rollout(grid, starts, goals, CSPIBTShield(grid, goals, stall_steps=2))[0]
    assert rollout(grid, starts, goals, CSPIBTShield(grid, goals, stall_steps=0, top_priority=True))[0]


def test_a_rescue_plan_ends_a_livelock_the_preferences_cannot_leave() -> None:
    """Without the stall rule the corridor pair trades places forever; a rescue (the expert's plan from the
    livelocked configuration) ends it, and only once the pair has been stuck for rescue_after steps."""
    grid = corridor_with_pocket()
    starts, goals = np.array([[1, 0], [1, 6]]), np.array([[1, 6], [1, 0]])
    shield = CSPIBTShield(grid, goals, stall_steps=0, rescue_after=6, rescue_steps=32)
    solved, steps = rollout(grid, starts, goals, shield)
    assert solved and shield.rescues >= 1 and 0 < shield.rescued_steps <= steps
    assert steps > 6  # the first steps are the policy's own, under CS-PIBT
    # A rescue executes at most rescue_steps plan steps before the preferences resume.
    short = CSPIBTShield(grid, goals, stall_steps=0, rescue_after=6, rescue_steps=1)
    rollout(grid, starts, goals, short, steps=20)
    assert short.rescues >= 1 and short.rescued_steps == short.rescues


def test_no_rescue_while_an_agent_is_pinned() -> None:
    """An agent that sent no action cannot follow a joint plan, so the shield keeps to CS-PIBT."""
    grid = corridor_with_pocket()
    starts, goals = np.array([[1, 0], [1, 6], [0, 3]]), np.array([[1, 6], [1, 0], [0, 3]])
    shield = CSPIBTShield(grid, goals, stall_steps=0, rescue_after=2)
    dist = distance_maps(grid, goals)
    positions = starts
    for _ in range(20):
        q = greedy_q(grid, dist, positions)
        actions = shield(positions, q, pinned=np.array([False, False, True]))
        assert actions[2] == STAY
        positions, collided = resolve_moves(grid, positions, actions)
        assert not collided.any()
    assert shield.rescues == 0


def test_pinned_agents_stay_and_are_never_pushed() -> None:
    grid = corridor_with_pocket()
    positions, goals = np.array([[1, 2], [1, 3]]), np.array([[1, 6], [1, 3]])
    q = greedy_q(grid, distance_maps(grid, goals), positions)
    free = cs_pibt(grid, positions, goals, q, np.array([1.0, 0.0]))
    assert free[1] != STAY  # unpinned, the parked agent gives way
    pinned = cs_pibt(grid, positions, goals, q, np.array([1.0, 0.0]), pinned=np.array([False, True]))
    assert pinned[1] == STAY and pinned[0] != RIGHT


@st.composite
def shield_inputs(draw: st.DrawFn) -> tuple:
    seed = draw(st.integers(0, 2**31 - 1))
    size = draw(st.integers(3, 9))
    density = draw(st.sampled_from([0.0, 0.1, 0.3]))
    free_cells = size * size * (1 - density)
    agents = draw(st.integers(1, max(1, min(16, int(free_cells) // 3))))
    rng = np.random.default_rng(seed)
    try:
        grid, starts, goals = random_instance(rng, size, agents, density)
    except ValueError:
        grid, starts, goals = random_instance(rng, size, 1, 0.0)
    n = len(starts)
    # Few distinct Q levels, so ties occur; priorities with ties too (broken by index).
    q = rng.integers(-3, 3, size=(n, NUM_ACTIONS)).astype(np.float64)
    priorities = rng.integers(0, 4, size=n).astype(np.float64)
    distance_order = rng.random(n) < draw(st.sampled_from([0.0, 0.3]))
    return grid, starts, goals, q, priorities, distance_order


def top_cells(grid: np.ndarray, positions: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Each agent's best-valued move that stays on a free cell (ties by action order)."""
    out = []
    for p, row in zip(positions, q, strict=True):
        for a in np.argsort(-row, kind="stable"):
            u = p + ACTIONS[a]
            if (0 <= u).all() and (u < grid.shape).all() and grid[u[0], u[1]] == 0:
                out.append(u)
                break
    return np.array(out)


@settings(max_examples=300, deadline=None)
@given(shield_inputs())
def test_shield_properties(inputs: tuple) -> None:
    grid, positions, goals, q, priorities, distance_order = inputs
    actions = cs_pibt(grid, positions, goals, q, priorities, distance_order)
    # Legal: every action is applied by the world as it is (no vertex, swap, obstacle or off-map move).
    new, collided = resolve_moves(grid, positions, actions)
    assert not collided.any()
    assert (new == positions + ACTIONS[actions]).all()
    assert len({tuple(c) for c in new.tolist()}) == len(new)
    # Deterministic.
    assert cs_pibt(grid, positions, goals, q, priorities, distance_order).tolist() == actions.tolist()
    # A top choice is denied only where taking it would conflict with the others' moves.
    top = top_cells(grid, positions, q)
    cell_of = {tuple(c): i for i, c in enumerate(new.tolist())}
    standing = {tuple(c): i for i, c in enumerate(positions.tolist())}
    for i in np.flatnonzero(~distance_order):
        c = tuple(top[i].tolist())
        if tuple(new[i].tolist()) == c:
            continue
        k = standing.get(c)
        assert c in cell_of or (k is not None and tuple(new[k].tolist()) == tuple(positions[i].tolist())), \
            f"agent {i} denied a free top choice {c}"
    # The agent deciding first keeps a vacant top choice.
    first = int(np.argmax(priorities))
    if not distance_order[first] and tuple(top[first].tolist()) not in standing:
        assert (new[first] == top[first]).all()
    # Proposals the world applies without a collision pass unchanged.
    proposed = q.argmax(axis=1)
    _, proposed_collided = resolve_moves(grid, positions, proposed)
    if not proposed_collided.any():
        plain = cs_pibt(grid, positions, goals, q, priorities)
        assert plain.tolist() == proposed.tolist()


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(6, 12), st.integers(2, 12))
def test_shielded_episodes_never_collide(seed: int, size: int, agents: int) -> None:
    rng = np.random.default_rng(seed)
    try:
        grid, starts, goals = random_instance(rng, size, agents, 0.2)
    except ValueError:
        return  # too crowded for the generator
    rollout(grid, starts, goals, CSPIBTShield(grid, goals), steps=40)


def test_bad_input_is_refused_in_one_line() -> None:
    grid = corridor_with_pocket()
    positions, goals = np.array([[1, 0], [1, 6]]), np.array([[1, 6], [1, 0]])
    with pytest.raises(ValueError, match=r"q_values must have shape \(2, 5\)"):
        cs_pibt(grid, positions, goals, np.zeros((2, 4)), np.zeros(2))
    with pytest.raises(ValueError, match="q_values must be finite.*agent 1"):
        cs_pibt(grid, positions, goals, np.array([[0.0] * 5, [0, np.nan, 0, 0, 0]]), np.zeros(2))
    with pytest.raises(ValueError, match="priorities must be 2 finite numbers"):
        cs_pibt(grid, positions, goals, np.zeros((2, 5)), np.zeros(3))
    with pytest.raises(ValueError, match="unknown shield 'pibt'"):
        ShieldConfig("pibt")
    with pytest.raises(ValueError, match="stall steps must be >= 0"):
        ShieldConfig("cs-pibt", stall_steps=-1)
    with pytest.raises(ValueError, match="rescue-after must be >= 0"):
        ShieldConfig("cs-pibt", rescue_after=-1)
    with pytest.raises(ValueError, match="rescue steps and iterations must be >= 1"):
        ShieldConfig("cs-pibt", rescue_steps=0)
    with pytest.raises(ValueError, match="rescue steps and iterations must be >= 1"):
        CSPIBTShield(grid, goals, rescue_iterations=0)


class StubbornPolicy:
    """An EpisodePolicy with Q values (``last_q``), as a learned one has, that never gives way."""

    last_q: np.ndarray | None = None

    def reset(self, world: MAPFWorld) -> None:
        self.last_q = None

    def act(self, world: MAPFWorld) -> tuple[np.ndarray, np.ndarray]:
        self.last_q = greedy_q(world.grid, world.goal_distances, world.positions)
        return self.last_q.argmax(axis=1), evaluate.NO_REQUESTS


def test_run_case_with_the_shield_records_proposed_and_applied_actions() -> None:
    grid = corridor_with_pocket()
    starts, goals = np.array([[1, 0], [1, 6]]), np.array([[1, 6], [1, 0]])
    plain = evaluate.run_case(StubbornPolicy(), 0, grid, starts, goals, max_steps=60)
    assert not plain.success
    shielded = evaluate.run_case(StubbornPolicy(), 0, grid, starts, goals, record_trace=True, max_steps=60,
                                 shield=ShieldConfig("cs-pibt"))
    assert shielded.success and shielded.shield_changes > 0
    changed = sum(int((applied != proposed).sum()) for _, _, applied, _, _, proposed in shielded.trace)
    assert changed == shielded.shield_changes
    with pytest.raises(ValueError, match="needs a policy with Q values"):
        evaluate.run_case(evaluate.FollowPolicy(), 0, grid, starts, goals, shield=ShieldConfig("cs-pibt"))


def test_dcc_eval_shield_flags(lively_policy, tmp_path) -> None:  # noqa: ANN001
    from dcc_core.data.testsets import save

    grid = corridor_with_pocket()
    test_set = tmp_path / "7length_2agents_0.3density.pth"
    save(test_set, [(grid, np.array([[1, 0], [1, 6]]), np.array([[1, 6], [1, 0]]))])
    base = [str(BIN / "dcc-eval"), "--test-set", str(test_set), "--workers", "1", "--no-progress"]
    refused = subprocess.run([*base, "--policy", "follow", "--shield", "cs-pibt"], capture_output=True, text=True)
    assert refused.returncode == 2 and "--shield apply to learned policies" in refused.stderr
    bad = subprocess.run([*base, "--policy", str(lively_policy), "--shield-stall-steps", "-1"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "shield stall steps must be >= 0, got -1" in bad.stderr
    trace = tmp_path / "t.jsonl"
    done = subprocess.run([*base, "--policy", str(lively_policy), "--shield", "cs-pibt", "--max-steps", "20",
                           "--trace", str(trace), "--json", str(tmp_path / "r.json")], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    lines = [json.loads(line) for line in trace.read_text().splitlines()]
    assert lines and all(len(line["proposed"]) == len(line["actions"]) == 2 for line in lines)
    assert all(r > -0.5 for line in lines for r in line["rewards"])  # shielded: no collision reward ever
    record = json.loads((tmp_path / "r.json").read_text())
    assert record["shield"] == "cs-pibt"
    assert record["avg_shield_changes"] == sum(a != p for line in lines
                                               for a, p in zip(line["actions"], line["proposed"], strict=True))

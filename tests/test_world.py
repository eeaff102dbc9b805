"""Tests of dcc_core.world.mapf: each conflict rule by hand, invariants and agreement with the reference
loops (scripts/bench_world.py) over random instances, observation layout against a plain BFS oracle."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dcc_core.data.instances import random_instance
from dcc_core.world.grid import ACTIONS, STAY
from dcc_core.world.mapf import MAPFWorld, Rewards, fov_neighbours, resolve_moves

from .conftest import load_script

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
REWARDS = Rewards()

ReferenceWorld = load_script("bench_world").ReferenceWorld


def open_grid(size: int = 6) -> np.ndarray:
    return np.zeros((size, size), dtype=np.int64)


def resolve(grid: np.ndarray, positions: list[list[int]], actions: list[int]) -> tuple[list, list]:
    new, collided = resolve_moves(grid, np.array(positions), np.array(actions))
    return new.tolist(), collided.tolist()


# ---------------------------------------------------------------- conflict rules, hand-built cases


def test_free_moves_apply_the_action_offsets() -> None:
    positions = [[2, 2], [4, 4], [0, 5], [5, 0], [3, 0]]
    new, collided = resolve(open_grid(), positions, [UP, DOWN, LEFT, RIGHT, STAY])
    assert new == [[1, 2], [5, 4], [0, 4], [5, 1], [3, 0]]
    assert collided == [False] * 5


def test_off_map_and_obstacle_moves_are_undone() -> None:
    grid = open_grid()
    grid[2, 3] = 1
    new, collided = resolve(grid, [[0, 0], [5, 5], [2, 2]], [UP, RIGHT, RIGHT])
    assert new == [[0, 0], [5, 5], [2, 2]]
    assert collided == [True, True, True]


def test_head_on_swap_is_undone() -> None:
    new, collided = resolve(open_grid(), [[2, 2], [2, 3]], [RIGHT, LEFT])
    assert new == [[2, 2], [2, 3]]
    assert collided == [True, True]


def test_three_way_claim_lowest_index_wins() -> None:
    # Agents 0, 1, 2 reach cell (2, 2) from below, the left and the right.
    new, collided = resolve(open_grid(), [[3, 2], [2, 1], [2, 3]], [UP, RIGHT, LEFT])
    assert new == [[2, 2], [2, 1], [2, 3]]
    assert collided == [False, True, True]


@pytest.mark.parametrize("winner_side", ["left", "right"])
def test_lowest_index_wins_regardless_of_geometry(winner_side: str) -> None:
    left, right = [2, 1], [2, 3]
    positions = [left, right] if winner_side == "left" else [right, left]
    actions = [RIGHT, LEFT] if winner_side == "left" else [LEFT, RIGHT]
    new, collided = resolve(open_grid(), positions, actions)
    assert new[0] == [2, 2] and new[1] == positions[1]
    assert collided == [False, True]


def test_following_into_a_vacated_cell_is_allowed() -> None:
    # A chain of three moving right, the leader into a free cell.
    new, collided = resolve(open_grid(), [[1, 2], [1, 1], [1, 0]], [RIGHT, RIGHT, RIGHT])
    assert new == [[1, 3], [1, 2], [1, 1]]
    assert collided == [False, False, False]


@pytest.mark.parametrize("clockwise", [True, False])
def test_rotation_cycle_of_four_is_allowed(clockwise: bool) -> None:
    # 2x2 block: (1,1) (1,2) (2,2) (2,1) rotate one place.
    square = [[1, 1], [1, 2], [2, 2], [2, 1]]
    actions = [RIGHT, DOWN, LEFT, UP] if clockwise else [DOWN, LEFT, UP, RIGHT]
    expected = square[1:] + square[:1] if clockwise else square[-1:] + square[:-1]
    new, collided = resolve(open_grid(), square, actions)
    assert new == expected
    assert collided == [False] * 4


def test_rotation_cycle_of_eight_is_allowed() -> None:
    # The ring around cell (2, 2), every agent steps clockwise.
    ring = [[1, 1], [1, 2], [1, 3], [2, 3], [3, 3], [3, 2], [3, 1], [2, 1]]
    actions = [RIGHT, RIGHT, DOWN, DOWN, LEFT, LEFT, UP, UP]
    new, collided = resolve(open_grid(), ring, actions)
    assert new == ring[1:] + ring[:1]
    assert not any(collided)


def test_mover_blocked_by_staying_agent() -> None:
    new, collided = resolve(open_grid(), [[2, 2], [2, 3]], [RIGHT, STAY])
    assert new == [[2, 2], [2, 3]]
    assert collided == [True, False]


def test_cell_claimed_by_staying_agent_undoes_every_mover_even_the_lowest_index() -> None:
    # Agent 2 stays at (2, 2); movers 0 and 1 both want it: nobody gets it, lowest index included.
    new, collided = resolve(open_grid(), [[2, 1], [2, 3], [2, 2]], [RIGHT, LEFT, STAY])
    assert new == [[2, 1], [2, 3], [2, 2]]
    assert collided == [True, True, False]


def test_follower_of_blocked_agent_cascades() -> None:
    # Agent 0 stays; 1 walks into it; 2 and 3 follow 1: all undone one after the other.
    new, collided = resolve(open_grid(), [[2, 4], [2, 3], [2, 2], [2, 1]], [STAY, RIGHT, RIGHT, RIGHT])
    assert new == [[2, 4], [2, 3], [2, 2], [2, 1]]
    assert collided == [False, True, True, True]


def test_follower_of_obstacle_bounce_is_undone() -> None:
    grid = open_grid()
    grid[2, 4] = 1
    new, collided = resolve(grid, [[2, 3], [2, 2]], [RIGHT, RIGHT])
    assert new == [[2, 3], [2, 2]]
    assert collided == [True, True]


def test_follower_of_swapping_pair_is_undone() -> None:
    # 0 and 1 swap (undone); 2 follows 0 into 0's cell, which stays taken.
    new, collided = resolve(open_grid(), [[2, 2], [2, 3], [2, 1]], [RIGHT, LEFT, RIGHT])
    assert new == [[2, 2], [2, 3], [2, 1]]
    assert collided == [True, True, True]


def test_mover_into_cell_whose_occupant_lost_a_claim_is_undone() -> None:
    # 0 and 1 contest (1, 2): 0 wins, 1 is undone back to (1, 3), so 2 (following 1 from (1, 4)) is
    # undone too, and then 3 (following 2).
    new, collided = resolve(open_grid(), [[1, 1], [1, 3], [1, 4], [1, 5]], [RIGHT, LEFT, LEFT, LEFT])
    assert new == [[1, 2], [1, 3], [1, 4], [1, 5]]
    assert collided == [False, True, True, True]


def test_winner_of_a_claim_is_undone_when_the_vacating_occupant_comes_back() -> None:
    # Agent 0 at (2, 2) tries to leave into an obstacle and is undone; movers 1 and 2 that both
    # claimed (2, 2) are undone as well (lowest index 1 included).
    grid = open_grid()
    grid[1, 2] = 1
    new, collided = resolve(grid, [[2, 2], [2, 1], [2, 3]], [UP, RIGHT, LEFT])
    assert new == [[2, 2], [2, 1], [2, 3]]
    assert collided == [True, True, True]


def test_resolve_moves_rejects_bad_actions() -> None:
    with pytest.raises(ValueError, match="actions must lie in 0..4"):
        resolve_moves(open_grid(), np.array([[0, 0]]), np.array([5]))
    with pytest.raises(ValueError, match="positions must be"):
        resolve_moves(open_grid(), np.array([[0, 0]]), np.array([1, 2]))


# ---------------------------------------------------------------- rewards and episode


def test_rewards_table_and_finish() -> None:
    grid = open_grid()
    grid[0, 3] = 1
    # 0 moves freely, 1 stays on its goal, 2 stays off goal, 3 hits an obstacle.
    starts = np.array([[4, 4], [5, 5], [3, 0], [0, 2]])
    goals = np.array([[4, 3], [5, 5], [3, 1], [1, 2]])
    world = MAPFWorld(grid, starts, goals)
    result = world.step([LEFT, STAY, STAY, RIGHT])
    expected = [REWARDS.move, REWARDS.stay_on_goal, REWARDS.stay_off_goal, REWARDS.collision]
    np.testing.assert_allclose(result.rewards, expected)
    assert result.rewards.dtype == np.float32
    assert result.collided.tolist() == [False, False, False, True]
    assert not result.done and world.t == 1
    # The last two agents reach their goals: everyone gets the finish reward instead and it is done.
    result = world.step([STAY, STAY, RIGHT, DOWN])
    assert result.done and world.done and world.t == 2
    np.testing.assert_allclose(result.rewards, [REWARDS.finish] * 4)
    with pytest.raises(RuntimeError, match="finished episode"):
        world.step([STAY] * 4)


def test_max_steps_default_follows_map_size() -> None:
    assert MAPFWorld(open_grid(40), [[0, 0]], [[1, 1]]).max_steps == 256
    assert MAPFWorld(open_grid(80), [[0, 0]], [[1, 1]]).max_steps == 386
    assert MAPFWorld(open_grid(80), [[0, 0]], [[1, 1]], max_steps=10).max_steps == 10


def test_last_action_onehot() -> None:
    world = MAPFWorld(open_grid(), [[2, 2], [4, 4]], [[0, 0], [5, 5]])
    assert world.last_actions.tolist() == [-1, -1]
    _, last = world.observe()
    assert last.dtype == np.float32 and not last.any()
    world.step([UP, STAY])
    _, last = world.observe()
    assert last.tolist() == [[1, 0, 0, 0, 0], [0, 0, 0, 0, 1]]


@pytest.mark.parametrize(
    ("starts", "goals", "message"),
    [
        ([[0, 0], [0, 0]], [[1, 1], [2, 2]], "starts share cell"),
        ([[0, 0], [0, 1]], [[2, 2], [2, 2]], "goals share cell"),
        ([[0, 0]], [[6, 0]], "off the 6x6 map"),
        ([[3, 3]], [[0, 0]], "on an obstacle"),
        ([[0, 0]], [[5, 5]], "unreachable"),
        ([[0, 0]], [[1, 1], [2, 2]], "goals must have the shape"),
    ],
)
def test_invalid_instances_are_rejected(starts: list, goals: list, message: str) -> None:
    grid = open_grid()
    grid[3, 3] = 1
    grid[4, 5] = grid[5, 4] = 1  # (5, 5) is walled off
    with pytest.raises(ValueError, match=message):
        MAPFWorld(grid, starts, goals)


def test_set_positions_validates_and_updates_done() -> None:
    world = MAPFWorld(open_grid(), [[0, 0], [1, 1]], [[2, 2], [3, 3]])
    world.set_positions([[2, 2], [3, 3]])
    assert world.done and world.on_goal().all()
    with pytest.raises(ValueError, match="positions share cell"):
        world.set_positions([[2, 2], [2, 2]])
    with pytest.raises(ValueError, match="must have shape"):
        world.set_positions([[2, 2]])


# ---------------------------------------------------------------- property tests over random instances


def assert_step_invariants(grid: np.ndarray, before: np.ndarray, actions: np.ndarray,
                           after: np.ndarray, collided: np.ndarray) -> None:
    n = len(before)
    # Each agent ends either where its action takes it (not collided) or where it was (collided or stay).
    moved_to = before + ACTIONS[actions]
    ok = np.where(collided[:, None], after == before, after == moved_to).all(axis=1)
    assert ok.all()
    assert not (collided & (actions == STAY)).any()
    assert len(np.unique(after, axis=0)) == n, "two agents share a cell"
    assert ((after >= 0) & (after < np.array(grid.shape))).all(), "agent off the map"
    assert (grid[after[:, 0], after[:, 1]] == 0).all(), "agent on an obstacle"
    cell = {tuple(p): i for i, p in enumerate(before.tolist())}
    for i in range(n):
        j = cell.get(tuple(after[i]))
        if j is not None and j != i:
            assert not np.array_equal(after[j], before[i]), f"agents {i} and {j} swapped"


def bfs_oracle(grid: np.ndarray, goal: tuple[int, int]) -> dict[tuple[int, int], int]:
    dist = {goal: 0}
    queue = deque([goal])
    while queue:
        x, y = queue.popleft()
        for dx, dy in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            nxt = (x + dx, y + dy)
            inside = 0 <= nxt[0] < grid.shape[0] and 0 <= nxt[1] < grid.shape[1]
            if inside and grid[nxt] == 0 and nxt not in dist:
                dist[nxt] = dist[(x, y)] + 1
                queue.append(nxt)
    return dist


def observation_oracle(grid: np.ndarray, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """(n, 6, 9, 9) built cell by cell from the definition, with a plain BFS per goal."""
    n = len(positions)
    obs = np.zeros((n, 6, 9, 9), dtype=bool)
    occupied = {tuple(p) for p in positions.tolist()}
    for i in range(n):
        dist = bfs_oracle(grid, tuple(goals[i]))
        px, py = positions[i]
        for a in range(9):
            for b in range(9):
                x, y = px + a - 4, py + b - 4
                if not (0 <= x < grid.shape[0] and 0 <= y < grid.shape[1]):
                    continue
                obs[i, 0, a, b] = (x, y) in occupied and (x, y) != (px, py)
                obs[i, 1, a, b] = grid[x, y] == 1
                if grid[x, y] == 0 and (x, y) in dist:
                    for k, (dx, dy) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
                        nd = dist.get((x + dx, y + dy))
                        obs[i, 2 + k, a, b] = nd is not None and nd < dist[(x, y)]
    return obs


instance_params = st.tuples(
    st.integers(0, 2**32 - 1),  # seed
    st.integers(5, 16),  # map size
    st.integers(1, 12),  # agents
    st.sampled_from([0.0, 0.15, 0.3, 0.45]),  # density
)


def _instance(seed: int, size: int, agents: int, density: float):
    rng = np.random.default_rng(seed)
    agents = min(agents, size * size // 6)
    return rng, *random_instance(rng, size, agents, density)


@settings(max_examples=60, deadline=None)
@given(instance_params)
def test_random_steps_keep_invariants_and_match_reference(params) -> None:
    rng, grid, starts, goals = _instance(*params)
    world = MAPFWorld(grid, starts, goals)
    reference = ReferenceWorld(grid, starts, goals)
    # Actions biased towards crowding: random, plus steps where every agent heads the same way.
    for _ in range(30):
        if world.done:
            break
        if rng.random() < 0.3:
            actions = np.full(world.num_agents, rng.integers(5))
        else:
            actions = rng.integers(0, 5, size=world.num_agents)
        before = world.positions.copy()
        on_goal_before = world.on_goal()
        result = world.step(actions)
        assert_step_invariants(grid, before, actions, world.positions, result.collided)
        ref_rewards, ref_done, ref_collided = reference.step(actions.tolist())
        np.testing.assert_array_equal(world.positions, reference.agents_pos)
        np.testing.assert_array_equal(result.collided, ref_collided)
        np.testing.assert_allclose(result.rewards, ref_rewards)
        assert result.done == ref_done
        if not result.done:
            expected = np.where(
                result.collided, REWARDS.collision,
                np.where(actions == STAY, np.where(on_goal_before, 0.0, -0.075), -0.075),
            )
            np.testing.assert_allclose(result.rewards, expected, rtol=1e-6)
        obs, last = world.observe()
        ref_obs, ref_last = reference.observe()
        np.testing.assert_array_equal(obs, ref_obs)
        np.testing.assert_array_equal(last, ref_last)


@settings(max_examples=25, deadline=None)
@given(instance_params)
def test_observation_equals_bfs_oracle(params) -> None:
    rng, grid, starts, goals = _instance(*params)
    world = MAPFWorld(grid, starts, goals)
    for _ in range(3):
        obs, _ = world.observe()
        assert obs.shape == (world.num_agents, 6, 9, 9) and obs.dtype == bool
        np.testing.assert_array_equal(obs, observation_oracle(grid, world.positions, goals))
        if world.done:
            break
        world.step(rng.integers(0, 5, size=world.num_agents))


def test_off_map_is_zero_in_every_channel_and_obstacles_read_one() -> None:
    grid = open_grid(5)
    grid[1, 0] = 1
    world = MAPFWorld(grid, [[0, 0], [0, 1]], [[4, 4], [4, 3]])
    obs, _ = world.observe()
    # Agent 0 at the corner: window rows/cols 0..3 are off the map.
    assert not obs[0, :, :4, :].any() and not obs[0, :, :, :4].any()
    assert obs[0, 1, 5, 4] and obs[0, 1].sum() == 1
    assert obs[0, 0, 4, 5] and obs[0, 0].sum() == 1  # agent 1 to the right; own cell is 0
    assert not obs[1, 0, 4, 4] and obs[1, 0, 4, 3]


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_determinism_under_a_seed(seed: int) -> None:
    def rollout(seed: int) -> list:
        rng = np.random.default_rng(seed)
        grid, starts, goals = random_instance(rng, 12, 6, density=0.3)
        world = MAPFWorld(grid, starts, goals)
        trace = [grid.tolist(), starts.tolist(), goals.tolist()]
        for _ in range(20):
            if world.done:
                break
            result = world.step(rng.integers(0, 5, size=6))
            trace.append((world.positions.tolist(), result.rewards.tolist()))
        return trace

    assert rollout(seed) == rollout(seed)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 30))
def test_fov_neighbours_match_brute_force(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    cells = rng.choice(15 * 15, size=n, replace=False)
    positions = np.stack(np.divmod(cells, 15), axis=1)
    result = fov_neighbours(positions)
    assert len(result) == n
    for i, (ids, offsets) in enumerate(result):
        expected = [j for j in range(n) if j != i and max(abs(positions[j] - positions[i])) <= 4]
        assert ids.tolist() == expected
        assert offsets.tolist() == [(positions[j] - positions[i]).tolist() for j in expected]
        for j in ids:  # symmetric
            assert i in result[j][0]


def test_world_fov_neighbours_uses_current_positions() -> None:
    world = MAPFWorld(open_grid(12), [[0, 0], [4, 4], [9, 8]], [[1, 1], [5, 5], [10, 10]])
    ids = [ids.tolist() for ids, _ in world.fov_neighbours()]
    assert ids == [[1], [0], []]
    world.step([STAY, DOWN, STAY])
    ids = [ids.tolist() for ids, _ in world.fov_neighbours()]
    assert ids == [[], [2], [1]]

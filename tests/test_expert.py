"""The centralized expert: plans obey the world rules, hand-made hard cases, determinism, the labeler."""

from __future__ import annotations

import numpy as np
import pytest

from dcc_core.data.instances import random_instance
from dcc_core.planning import expert
from dcc_core.world.grid import ACTIONS, distance_maps
from dcc_core.world.mapf import MAPFWorld, resolve_moves


def parse_map(text: str) -> tuple[np.ndarray, dict[str, tuple[int, int]]]:
    """'#' obstacle, '.' free, letters mark named free cells."""
    rows = [line.strip() for line in text.strip().splitlines()]
    grid = np.array([[1 if c == "#" else 0 for c in row] for row in rows], dtype=np.int64)
    marks = {c: (x, y) for x, row in enumerate(rows) for y, c in enumerate(row) if c not in "#."}
    return grid, marks


def rule_violations(grid: np.ndarray, plan: np.ndarray) -> list[str]:
    """Independent check of consecutive configurations against the world's rules."""
    problems = []
    free_cells = {tuple(c) for c in np.argwhere(grid == 0)}
    for t in range(len(plan)):
        cells = [tuple(c) for c in plan[t]]
        if len(set(cells)) != len(cells):
            problems.append(f"t={t}: two agents share a cell")
        if not set(cells) <= free_cells:
            problems.append(f"t={t}: an agent is on an obstacle or off the map")
        if t == 0:
            continue
        before = [tuple(c) for c in plan[t - 1]]
        where = {c: i for i, c in enumerate(before)}
        for i, (a, b) in enumerate(zip(before, cells, strict=True)):
            if abs(a[0] - b[0]) + abs(a[1] - b[1]) > 1:
                problems.append(f"t={t}: agent {i} jumps {a} -> {b}")
            j = where.get(b)
            if j is not None and j != i and cells[j] == a:
                problems.append(f"t={t}: agents {i} and {j} swap")
    return problems


def assert_plan_ok(grid: np.ndarray, starts: np.ndarray, goals: np.ndarray, plan: np.ndarray | None,
                   max_steps: int = 256) -> None:
    assert plan is not None
    assert plan.dtype == np.int64 and plan.shape[1:] == starts.shape
    assert len(plan) - 1 <= max_steps
    assert (plan[0] == starts).all() and (plan[-1] == goals).all()
    on_goal = (plan == goals).all(axis=2).all(axis=1)
    assert on_goal.argmax() == len(plan) - 1, "the plan must stop the first time all agents are on goal"
    assert rule_violations(grid, plan) == []
    # The same plan executed by the world itself: no move is ever undone.
    positions = starts
    for actions in expert.plan_actions(plan):
        positions, collided = resolve_moves(grid, positions, actions)
        assert not collided.any()
    assert (positions == goals).all()


def makespan_lower_bound(grid: np.ndarray, starts: np.ndarray, goals: np.ndarray) -> int:
    dist = distance_maps(grid, goals)
    return int(dist[np.arange(len(goals)), starts[:, 0], starts[:, 1]].max())


@pytest.mark.parametrize(("size", "agents", "seed"), [(10, 8, 0), (20, 16, 1), (20, 32, 2), (40, 64, 3)])
def test_random_plans_are_legal_and_short(size: int, agents: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(3):
        grid, starts, goals = random_instance(rng, size, agents, 0.3)
        plan = expert.solve(grid, starts, goals, max_steps=256, time_limit_s=10)
        if plan is None:  # a generated case can be unsolvable (two agents in a dead-end corridor)
            continue
        assert_plan_ok(grid, starts, goals, plan)
        assert len(plan) - 1 >= makespan_lower_bound(grid, starts, goals)


def test_corridor_swap_uses_the_side_pocket() -> None:
    grid, m = parse_map("""
        #######
        #a...b#
        ###.###
        #######
    """)
    starts = np.array([m["a"], m["b"]])
    goals = np.array([m["b"], m["a"]])
    # PIBT alone can't make them pass; LaCAM must send one into the pocket below the middle cell.
    assert expert.pibt_solve(grid, starts, goals, max_steps=100, swap=False) is None
    plan = expert.solve(grid, starts, goals, max_steps=100, time_limit_s=5)
    assert_plan_ok(grid, starts, goals, plan, max_steps=100)
    assert (plan == [2, 3]).all(axis=2).any(), "someone must step into the pocket"


def test_bottleneck_between_two_rooms() -> None:
    grid, m = parse_map("""
        #########
        #a.c#b.d#
        #...e...#
        #g.h#f.i#
        #########
    """)
    left, right = ["a", "c", "g", "h"], ["b", "d", "f", "i"]
    starts = np.array([m[k] for k in left + right])
    goals = np.array([m[k] for k in right + left])  # everyone crosses the one-cell door e
    plan = expert.solve(grid, starts, goals, max_steps=256, time_limit_s=10)
    assert_plan_ok(grid, starts, goals, plan)


def test_dead_end_corridor_without_room_to_pass_is_unsolvable_and_fast() -> None:
    grid, m = parse_map("""
        #####
        #abc#
        #####
    """)
    starts = np.array([m["a"], m["b"]])
    goals = np.array([m["b"], m["c"]])
    assert expert.solve(grid, starts, goals, max_steps=256, time_limit_s=5) is not None  # following works
    swapped = np.array([m["b"], m["a"]])
    assert expert.solve(grid, starts, swapped, max_steps=256, time_limit_s=5) is None  # can't pass


def test_single_agent_follows_a_shortest_path() -> None:
    rng = np.random.default_rng(5)
    grid, starts, goals = random_instance(rng, 20, 1, 0.3)
    plan = expert.solve(grid, starts, goals)
    assert_plan_ok(grid, starts, goals, plan)
    assert len(plan) - 1 == makespan_lower_bound(grid, starts, goals)


def test_all_on_goal_gives_the_start_alone_and_max_steps_is_respected() -> None:
    grid, m = parse_map("""
        #######
        #a...b#
        #######
    """)
    starts = np.array([m["a"]])
    assert expert.solve(grid, starts, starts).shape == (1, 1, 2)
    goals = np.array([m["b"]])
    assert expert.solve(grid, starts, goals, max_steps=3) is None  # needs 4
    assert len(expert.solve(grid, starts, goals, max_steps=4)) == 5


def test_agents_in_separate_components_are_planned_together() -> None:
    grid, m = parse_map("""
        #########
        #a.....b#
        #########
        #c.d#####
        #########
    """)
    starts = np.array([m["a"], m["c"]])
    goals = np.array([m["b"], m["d"]])
    plan = expert.solve(grid, starts, goals)
    assert_plan_ok(grid, starts, goals, plan)
    assert len(plan) - 1 == 6  # the longer group sets the makespan; the other waits on its goal


def test_solve_is_deterministic_and_the_seed_matters_only_in_detail() -> None:
    rng = np.random.default_rng(11)
    grid, starts, goals = random_instance(rng, 40, 64, 0.3)
    first = expert.solve(grid, starts, goals)
    second = expert.solve(grid, starts, goals)
    assert first is not None and np.array_equal(first, second)
    other = expert.solve(grid, starts, goals, config=expert.SolverConfig(seed=1))
    assert_plan_ok(grid, starts, goals, other)


def test_time_limit_is_respected() -> None:
    rng = np.random.default_rng(12)
    grid, starts, goals = random_instance(rng, 40, 64, 0.3)
    assert makespan_lower_bound(grid, starts, goals) > 32  # more search steps than one deadline check
    assert expert.solve(grid, starts, goals, time_limit_s=0.0) is None
    assert expert.pibt_solve(grid, starts, goals, time_limit_s=0.0) is None


def test_lacam_beats_plain_pibt_on_64_agents() -> None:
    rng = np.random.default_rng(2024)
    solved = {"lacam": 0, "pibt": 0}
    for _ in range(8):
        grid, starts, goals = random_instance(rng, 40, 64, 0.3)
        solved["lacam"] += expert.solve(grid, starts, goals, time_limit_s=10) is not None
        solved["pibt"] += expert.pibt_solve(grid, starts, goals) is not None
    assert solved["lacam"] >= 7
    assert solved["lacam"] >= solved["pibt"]


def assert_legal_step(grid: np.ndarray, positions: np.ndarray, actions: np.ndarray) -> np.ndarray:
    assert actions.dtype == np.int64 and actions.shape == (len(positions),)
    new_positions, collided = resolve_moves(grid, positions, actions)
    assert not collided.any()
    assert rule_violations(grid, np.stack([positions, new_positions])) == []
    return new_positions


def random_configuration(rng: np.random.Generator, grid: np.ndarray, n: int) -> np.ndarray:
    free = np.argwhere(grid == 0)
    return free[rng.choice(len(free), n, replace=False)]


def test_expert_actions_are_collision_free_from_random_configurations() -> None:
    rng = np.random.default_rng(3)
    for trial in range(60):
        size, n = (8, 20) if trial % 2 else (40, 64)  # the small map is crowded: lots of pushing
        grid, _, goals = random_instance(rng, size, n, 0.2)
        # Positions anywhere in each goal's component (the labeler sees learner states, not starts).
        positions = goals.copy()
        for _ in range(5):
            positions = resolve_moves(grid, positions, rng.integers(0, 5, n))[0]
        dist = distance_maps(grid, goals)
        actions = expert.expert_actions(grid, positions, goals, dist)
        new_positions = assert_legal_step(grid, positions, actions)
        d_before = dist[np.arange(n), positions[:, 0], positions[:, 1]]
        d_after = dist[np.arange(n), new_positions[:, 0], new_positions[:, 1]]
        assert (d_after < d_before).any() or (d_before == 0).all()  # somebody makes progress
        assert np.array_equal(actions, expert.expert_actions(grid, positions, goals))  # dist is only a cache
        seeded = expert.expert_actions(grid, positions, goals, dist, seed=trial)
        assert_legal_step(grid, positions, seeded)


def test_expert_actions_follow_and_let_the_farthest_agent_go_first() -> None:
    grid, m = parse_map("""
        #######
        #ab...#
        #######
    """)
    positions = np.array([m["a"], m["b"]])
    goals = np.array([[1, 4], [1, 5]])
    actions = expert.expert_actions(grid, positions, goals)
    assert actions.tolist() == [3, 3]  # agent 0 follows agent 1 into the cell it vacates
    assert_legal_step(grid, positions, actions)
    # Two agents want the middle cell; the one farther from its goal (agent 1, 3 steps vs 2) gets it,
    # although agent 0 has the lower index.
    grid, m = parse_map("""
        #####
        #a.b#
        ##.##
        ##c##
        #####
    """)
    positions = np.array([m["a"], m["b"]])
    goals = np.array([m["b"], m["c"]])
    new_positions = assert_legal_step(grid, positions, expert.expert_actions(grid, positions, goals))
    assert new_positions.tolist() == [list(m["a"]), [1, 2]]


def test_pibt_labeler_solves_a_rollout_alone() -> None:
    rng = np.random.default_rng(8)
    grid, starts, goals = random_instance(rng, 20, 24, 0.3)
    world = MAPFWorld(grid, starts, goals)
    labeler = expert.PIBTLabeler(grid, goals, world.goal_distances, seed=0)
    while not world.done and world.t < world.max_steps:
        result = world.step(labeler(world.positions))
        assert not result.collided.any()
    assert world.done


def test_plan_actions_reproduce_the_plan() -> None:
    rng = np.random.default_rng(4)
    grid, starts, goals = random_instance(rng, 16, 10, 0.3)
    plan = expert.solve(grid, starts, goals)
    assert plan is not None
    actions = expert.plan_actions(plan)
    assert actions.shape == (len(plan) - 1, len(starts))
    assert np.array_equal(plan[:-1] + ACTIONS[actions], plan[1:])
    with pytest.raises(ValueError, match="not one action"):
        expert.plan_actions(np.array([[[0, 0]], [[2, 0]]]))


def test_bad_input_raises_a_clear_error() -> None:
    grid, m = parse_map("""
        #####
        #a#b#
        #c.d#
        #####
        #e.f#
        #####
    """)
    ok_starts = np.array([m["a"], m["b"]])
    ok_goals = np.array([m["c"], m["d"]])
    with pytest.raises(ValueError, match="unreachable"):
        expert.solve(grid, ok_starts, np.array([m["e"], m["d"]]))
    with pytest.raises(ValueError, match="obstacle"):
        expert.solve(grid, np.array([[0, 0], m["b"]]), ok_goals)
    with pytest.raises(ValueError, match="share"):
        expert.solve(grid, np.array([m["a"], m["a"]]), ok_goals)
    with pytest.raises(ValueError, match="off the"):
        expert.solve(grid, np.array([[9, 9], m["b"]]), ok_goals)
    with pytest.raises(ValueError, match="shape"):
        expert.solve(grid, ok_starts, ok_goals[:1])
    with pytest.raises(ValueError, match="max_steps"):
        expert.solve(grid, ok_starts, ok_goals, max_steps=-1)
    with pytest.raises(ValueError, match="position"):
        expert.expert_actions(grid, np.array([m["e"], m["b"]]), ok_goals)
    with pytest.raises(ValueError, match="dist must have shape"):
        expert.expert_actions(grid, ok_starts, ok_goals, dist=np.zeros((1, 6, 5)))
    with pytest.raises(ValueError, match="priorities"):
        expert.expert_actions(grid, ok_starts, ok_goals, priorities=np.zeros(3))


def test_stalled_agents_are_labelled_in_an_order_they_can_observe():
    # A head-on pair in a corridor with one side pocket. Which of them backs off is decided, in plain
    # PIBT, by priorities that come from the histories (start distances); once both have stood still for
    # ``stall_steps``, the stall rule decides it by their cells, so two histories give the same labels.
    grid = np.ones((3, 5), np.int64)
    grid[0, :] = 0
    grid[1, 2] = 0
    goals = np.array([[0, 4], [0, 0]])
    stalled = np.array([[0, 1], [0, 2]])
    histories = (np.array([[0, 0], [0, 3]]), np.array([[0, 2], [0, 3]]))  # agent 0, then agent 1 farther

    def labels_once_stalled(stall_steps: int, history: np.ndarray) -> list[list[int]]:
        labeler = expert.PIBTLabeler(grid, goals, seed=None, stall_steps=stall_steps)  # ties without chance
        labeler(history)
        labels = [labeler(stalled).tolist() for _ in range(5)]
        return labels[2:]  # both agents have stood still for >= 2 steps

    plain = [labels_once_stalled(0, h) for h in histories]
    ruled = [labels_once_stalled(2, h) for h in histories]
    assert plain[0] != plain[1], "the check needs plain PIBT's labels to depend on the history"
    assert ruled[0] == ruled[1]

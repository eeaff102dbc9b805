"""Lifelong MAPF (a new goal on arrival; throughput) in the world, the shields and dcc-eval; the POGEMA adapter."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dcc_core import evaluate, pogema
from dcc_core.data.instances import random_instance
from dcc_core.data.trace import read_trace
from dcc_core.episode import Episode
from dcc_core.planning.shield import ShieldConfig
from dcc_core.world.grid import ACTIONS, STAY
from dcc_core.world.mapf import MAPFWorld
from dcc_core.world.tasks import SeededTasks, TaskList

ROOT = Path(__file__).resolve().parents[1]
POLICY = ROOT / "models" / "dcc_policy.pt"
MOVINGAI = ROOT / "tests" / "data" / "movingai"
RIGHT, DOWN = 3, 1


def task_file(tmp_path: Path, tasks: object) -> Path:
    path = tmp_path / "tasks.json"
    path.write_text(json.dumps({"tasks": tasks}))
    return path


def test_an_agent_on_its_goal_gets_the_next_one_at_the_next_step(tmp_path: Path) -> None:
    grid = np.zeros((3, 4), dtype=np.int64)
    tasks = TaskList(task_file(tmp_path, [[[0, 0], [0, 3]]]))
    world = MAPFWorld(grid, [[0, 0]], [[0, 2]], max_steps=10, tasks=tasks)
    for _ in range(2):
        result = world.step([RIGHT])
    assert result.reached.tolist() == [True] and not result.done
    assert world.goals.tolist() == [[0, 0]]  # the first task of the file follows the instance's own goal
    assert world.reached_log == [(2, 0, (0, 2))]
    obs, _ = world.observe()
    # The observation already steers towards the new goal: "left lowers the distance" at the agent's cell.
    assert obs[0, 2 + 2, 4, 4] and not obs[0, 2 + 3, 4, 4]
    world.step([2])
    world.step([2])
    assert world.goals_reached.tolist() == [2] and world.goals.tolist() == [[0, 3]]
    assert world.throughput == pytest.approx(2 / 4)


def test_one_shot_worlds_are_unchanged_by_the_lifelong_mode() -> None:
    world = MAPFWorld(np.zeros((2, 2), dtype=np.int64), [[0, 0]], [[0, 1]])
    result = world.step([RIGHT])
    assert result.done and result.reached is None and world.goals.tolist() == [[0, 1]]


def test_seeded_tasks_are_free_reachable_cells_no_other_agent_aims_at() -> None:
    rng = np.random.default_rng(3)
    grid, starts, goals = random_instance(rng, 12, 8, 0.3)
    worlds = [MAPFWorld(grid, starts, goals, tasks=SeededTasks(5)) for _ in range(2)]
    for world in worlds:
        for t in range(200):
            # Everyone teleports onto its goal: the task source must keep goals distinct every time.
            world.positions = world.goals.copy()
            world._on_goal_before[:] = False  # as if each had just stepped onto its goal
            world._next_tasks()
            assert len({tuple(g) for g in world.goals.tolist()}) == 8
            assert (grid[world.goals[:, 0], world.goals[:, 1]] == 0).all()
            world.t = t + 1
    assert worlds[0].goals.tolist() == worlds[1].goals.tolist()  # seeded: the same stream twice
    other = MAPFWorld(grid, starts, goals, tasks=SeededTasks(6))
    other.positions = other.goals.copy()
    other._next_tasks()
    first = MAPFWorld(grid, starts, goals, tasks=SeededTasks(5))
    first.positions = first.goals.copy()
    first._next_tasks()
    assert other.goals.tolist() != first.goals.tolist()


@pytest.mark.parametrize(
    ("tasks", "message"),
    [
        ([[[0, 1]], [[5, 0]]], "tasks[1][0]: goal [5, 0] is off the 3x4 map"),
        ([[[0, 1], [1, 1]], [[0, 2]]], "tasks[0][1]: goal [1, 1] is on an obstacle"),
        ([[[0, 1]], [[0, "a"]]], "tasks[1][0]: expected [x, y] integers, got [0, 'a']"),
        ([[[0, 1]]], "tasks: 1 goal lists for 2 agents"),
    ],
)
def test_bad_task_files_are_refused_naming_the_entry(tmp_path: Path, tasks: list, message: str) -> None:
    grid = np.zeros((3, 4), dtype=np.int64)
    grid[1, 1] = 1
    path = task_file(tmp_path, tasks)
    with pytest.raises(ValueError) as error:
        MAPFWorld(grid, [[0, 0], [2, 3]], [[0, 3], [2, 0]], tasks=TaskList(path))
    assert str(error.value) == f"{path}: {message}"


@pytest.mark.parametrize("shield", ["cs-pibt", "distributed"])
def test_shielded_lifelong_runs_have_no_conflict_and_keep_reaching_goals(shield: str) -> None:
    rng = np.random.default_rng(11)
    grid, starts, goals = random_instance(rng, 12, 12, 0.2)
    episode = Episode(grid, starts, goals, max_steps=300, shield=ShieldConfig(shield), tasks=SeededTasks(0))
    world = episode.world
    late = 0
    while not episode.over:
        # Q values that prefer the shortest-path move: the shield must keep it conflict-free and moving.
        d = world.goal_distances
        q = np.zeros((world.num_agents, 5))
        for i, (x, y) in enumerate(world.positions):
            for a, (dx, dy) in enumerate(ACTIONS[:STAY]):
                u, v = x + dx, y + dy
                if 0 <= u < grid.shape[0] and 0 <= v < grid.shape[1] and d[i, u, v] < d[i, x, y]:
                    q[i, a] = 1.0
        step = episode.step(q.argmax(axis=1), q)
        late += int(step.reached.sum()) if step.t >= 200 else 0
    assert episode.conflicts.count == 0
    assert world.goals_reached.sum() >= 40 and late > 0  # still delivering in the last 100 steps: no livelock


def dcc_eval(capsys: pytest.CaptureFixture, *args: str) -> tuple[int, str]:
    """dcc-eval in this process (a subprocess would spend most of the test importing torch): (code, stderr)."""
    try:
        code = evaluate.main([*args, "--no-progress", "--workers", "1"])
    except SystemExit as exit_:
        code = int(exit_.code or 0)
    return code, capsys.readouterr().err


def test_dcc_eval_lifelong_reports_throughput_and_traces_deterministically(tmp_path: Path,
                                                                           capsys: pytest.CaptureFixture) -> None:
    args = ["--policy", str(POLICY), "--lifelong", "--steps", "40", "--map", str(MOVINGAI / "room-12-8.map"),
            "--scen", str(MOVINGAI / "room-12-8-random-1.scen"), "--agents", "4", "--shield", "cs-pibt"]
    runs = []
    for k in range(2):
        out = tmp_path / f"r{k}.json"
        code, err = dcc_eval(capsys, *args, "--json", str(out), "--trace", str(tmp_path / f"t{k}.jsonl"))
        assert code == 0, err
        runs.append(json.loads(out.read_text()))
    record = runs[0]
    assert record["lifelong"] and record["steps"] == 40
    assert record["throughput"] == pytest.approx(record["goals_reached"] / 40)
    assert record["goals_reached"] > 0 and record["conflicts"] == 0
    assert read_trace(tmp_path / "t0.jsonl") == read_trace(tmp_path / "t1.jsonl")
    assert len(read_trace(tmp_path / "t0.jsonl")) == 40  # a lifelong case always runs all its steps


def test_dcc_eval_refuses_a_bad_task_file_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = task_file(tmp_path, [[[0, 99]]] * 4)
    code, err = dcc_eval(capsys, "--policy", "follow", "--lifelong", "--steps", "5", "--map",
                         str(MOVINGAI / "room-12-8.map"), "--scen", str(MOVINGAI / "room-12-8-random-1.scen"),
                         "--agents", "4", "--tasks", str(path))
    assert code == 1
    assert err.count("\n") == 1 and f"{path}: tasks[0][0]: goal [0, 99] is off the" in err


# ---------------------------------------------------------------- POGEMA


def test_actions_map_to_pogemas_order() -> None:
    # POGEMA: stay, up, down, left, right; ours: up, down, left, right, stay.
    assert pogema.TO_POGEMA.tolist() == [1, 2, 3, 4, 0]
    for ours, theirs in enumerate(pogema.TO_POGEMA):
        assert tuple(ACTIONS[ours]) == pogema.POGEMA_MOVES[theirs]


def write_suite(tmp_path: Path, maps: list[str], agents: list[int]) -> Path:
    (tmp_path / "maps.yaml").write_text(json.dumps({"tiny": "....\n.#..\n....\n", "other": "..\n.."}))
    config = {"environment": {"collision_system": "soft", "on_target": "nothing", "max_episode_steps": 16,
                              "observation_type": "MAPF", "seed": 0, "map_name": {"grid_search": maps},
                              "num_agents": {"grid_search": agents}}}
    path = tmp_path / "suite.yaml"
    path.write_text(json.dumps(config))  # JSON is YAML
    return path


@pytest.mark.parametrize(
    ("maps", "agents", "message"),
    [
        (["tiny", "nowhere"], [2], "environment.map_name[1]: unknown map 'nowhere'"),
        (["tiny"], [2, 12], "environment.num_agents[1]: 12 agents exceed the 11 free cells of map 'tiny'"),
    ],
)
def test_bad_pogema_configs_are_refused_naming_file_entry_value(tmp_path: Path, maps: list[str], agents: list[int],
                                                                message: str, capsys: pytest.CaptureFixture) -> None:
    path = write_suite(tmp_path, maps, agents)
    with pytest.raises(ValueError) as error:
        pogema.load_suite(path)
    assert str(error.value).startswith(f"{path}: {message}")
    code, err = dcc_eval(capsys, "--policy", str(POLICY), "--pogema", str(path))
    assert code == 1 and err.count("\n") == 1 and message in err


def test_the_benchmark_suites_load_with_their_maps() -> None:
    for name in ("01-random", "02-mazes"):
        suite = pogema.load_suite(ROOT / "data" / "pogema" / name / f"{name}-mapf.yaml")
        assert len(suite.map_names) == 128 and suite.agent_counts == [8, 16, 24, 32, 48, 64]
        assert set(suite.scenarios) == set(suite.map_names)
        assert suite.environment["collision_system"] == "soft" and not suite.lifelong


def test_a_pogema_episode_with_our_policy_and_shield() -> None:
    pytest.importorskip("pogema", reason=f"optional: {pogema.INSTALL_HINT}")
    suite = pogema.load_suite(ROOT / "data/pogema/01-random/01-random-mapf.yaml", max_maps=1)
    config = pogema.grid_config(suite, suite.map_names[0], 16)
    metrics = pogema.run_episode(pogema.DCCPogemaAlgorithm(POLICY, ShieldConfig("cs-pibt")), config)
    # Published DCC on this map at 16 agents: every agent arrives (CSR 1); the shield does not lose that.
    assert metrics["CSR"] == 1.0 and metrics["ISR"] == 1.0 and metrics["SoC"] >= 16
    assert metrics["requests"] > 0


class KeepGoal:
    """A task source with no other task to give: the agent keeps its goal (a pocket with every cell taken)."""

    def start(self, world: MAPFWorld) -> None:
        pass

    def next_goal(self, world: MAPFWorld, agent: int, goals: np.ndarray) -> np.ndarray:
        return goals[agent].copy()


def test_an_agent_left_on_its_goal_counts_its_arrival_once() -> None:
    world = MAPFWorld(np.zeros((1, 3), dtype=np.int64), [[0, 0]], [[0, 1]], max_steps=20, tasks=KeepGoal())
    world.step([RIGHT])
    for _ in range(5):
        world.step([STAY])
    assert world.goals_reached.tolist() == [1] and world.reached_log == [(1, 0, (0, 1))]
    world.step([RIGHT])
    world.step([2])  # away and back: a second arrival
    assert world.goals_reached.tolist() == [2]

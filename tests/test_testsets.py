"""Tests of dcc_core.data.testsets: format round trip, every malformed-file rejection, the CLI, committed data."""

from __future__ import annotations

import gzip
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from dcc_core.data import testsets
from dcc_core.data.instances import random_instance
from dcc_core.planning import expert

DATA_DIR = Path(__file__).resolve().parents[1] / "data" / "testsets"
PROJECT_SETS = [(40, n) for n in (4, 8, 16, 32, 64)] + [(80, n) for n in (4, 8, 16, 32, 64, 128)]


def small_cases(count: int = 5, size: int = 10, agents: int = 3, seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    return [random_instance(rng, size, agents, 0.3) for _ in range(count)]


def write_pickle(path: Path, obj: object, protocol: int = 4) -> Path:
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    return path


def assert_same_cases(a: list, b: list) -> None:
    assert len(a) == len(b)
    for case_a, case_b in zip(a, b, strict=True):
        for x, y in zip(case_a, case_b, strict=True):
            assert y.dtype == np.int64
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("name", ["10length_3agents_0.3density.pth", "10length_3agents_0.3density.pth.gz"])
def test_round_trip(tmp_path: Path, name: str) -> None:
    cases = small_cases()
    path = testsets.save(tmp_path / name, cases)
    assert (path.read_bytes()[:2] == testsets.GZIP_MAGIC) == name.endswith(".gz")
    assert_same_cases(cases, testsets.load(path))


def test_gzip_bytes_are_reproducible(tmp_path: Path) -> None:
    cases = small_cases()
    a = testsets.save(tmp_path / "a.pth.gz", cases).read_bytes()
    b = testsets.save(tmp_path / "b.pth.gz", cases).read_bytes()
    assert a == b


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_reads_a_plain_pickle_like_the_published_files(tmp_path: Path, protocol: int) -> None:
    # The authors wrote a list of tuples with pickle.dump; any protocol must load, as must other int dtypes.
    cases = small_cases()
    as_int32 = [tuple(a.astype(np.int32) for a in case) for case in cases]
    path = write_pickle(tmp_path / "40length_3agents_0.3density.pth", as_int32, protocol)
    assert_same_cases(cases, testsets.load(path))


def published_layout(cases: list, dtypes: list) -> list:
    """The authors' files: a list of tuples whose maps change dtype from case to case (int64 first, then float32)."""
    return [(grid.astype(dtype), starts, goals) for (grid, starts, goals), dtype in zip(cases, dtypes, strict=True)]


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.bool_, np.uint8, np.int8])
def test_maps_of_any_numeric_dtype_holding_0_and_1_load_as_int64(tmp_path: Path, dtype: type) -> None:
    cases = small_cases()
    path = write_pickle(tmp_path / "40length_3agents_0.3density.pth",
                        published_layout(cases, [np.int64] + [dtype] * (len(cases) - 1)), protocol=2)
    assert_same_cases(cases, testsets.load(path))


def test_a_goal_on_another_agents_start_is_accepted(tmp_path: Path) -> None:
    # The world allows it and MovingAI scenarios have it; only starts (and goals) must be distinct.
    cases = _bad(small_cases(), 2, _goal_on_other_start)
    assert_same_cases(cases, testsets.load(write_pickle(tmp_path / "g.pth", [tuple(c) for c in cases])))


def test_rectangular_maps_load(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    grid = (rng.random((6, 11)) < 0.2).astype(np.float32)
    grid[0, :4] = 0
    cases = [(grid, np.array([[0, 0], [0, 1]]), np.array([[0, 3], [0, 2]]))]
    loaded = testsets.load(write_pickle(tmp_path / "rect.pth", cases))
    assert loaded[0][0].shape == (6, 11) and loaded[0][0].dtype == np.int64


def test_filename_pattern() -> None:
    assert testsets.testset_filename(40, 16, 0.3) == "40length_16agents_0.3density.pth"
    assert testsets.testset_filename(80, 128, 0.3, compressed=True) == "80length_128agents_0.3density.pth.gz"
    assert testsets.parse_testset_filename("x/40length_16agents_0.3density.pth.gz") == (40, 16, 0.3)
    assert testsets.parse_testset_filename("cases.pth") is None


def _bad(cases: list, index: int, fn) -> list:
    cases = [list(case) for case in cases]
    cases[index] = fn(*cases[index])
    return cases


def _start_on_obstacle(grid, starts, goals):
    grid = grid.copy()
    grid[tuple(starts[1])] = 1
    return grid, starts, goals


def _goal_off_map(grid, starts, goals):
    goals = goals.copy()
    goals[2] = [grid.shape[0], 0]
    return grid, starts, goals


def _negative_start(grid, starts, goals):
    starts = starts.copy()
    starts[0] = [-1, 0]
    return grid, starts, goals


def _duplicate_starts(grid, starts, goals):
    starts = starts.copy()
    starts[1] = starts[0]
    return grid, starts, goals


def _goal_on_other_start(grid, starts, goals):
    goals = goals.copy()
    goals[0] = starts[1]
    return grid, starts, goals


def _unreachable_goal(grid, starts, goals):
    # A wall down column 5: agent 0 starts left of it, its goal is right of it.
    grid = np.zeros_like(grid)
    grid[:, 5] = 1
    return grid, np.array([[0, 0], [1, 0], [2, 0]]), np.array([[0, 9], [1, 1], [2, 1]])


def _value_at(grid, value, dtype):
    grid = grid.astype(dtype)
    grid[0, 1] = value
    return grid


MALFORMED = [
    ("3-D map", lambda g, s, t: (g[None], s, t), r"map must be a 2-D array, got shape \(1, 10, 10\)"),
    ("1-D map", lambda g, s, t: (g.ravel(), s, t), r"map must be a 2-D array, got shape \(100,\)"),
    ("starts (n, 3)", lambda g, s, t: (g, np.concatenate([s, s[:, :1]], axis=1), t), "starts must have shape"),
    ("goals shape", lambda g, s, t: (g, s, t[:-1]), "goals must have the shape of starts"),
    ("float starts", lambda g, s, t: (g, s.astype(float), t), "starts must hold integers"),
    ("map values", lambda g, s, t: (g * 2, s, t), r"map values must be 0 \(free\) or 1 \(obstacle\), got 2 at"),
    ("float map 0.5", lambda g, s, t: (_value_at(g, 0.5, np.float32), s, t), r"map values .*, got 0.5 at \[0, 1\]"),
    ("float map NaN", lambda g, s, t: (_value_at(g, np.nan, np.float64), s, t), r"map values .*, got nan at \[0, 1\]"),
    ("float map -1", lambda g, s, t: (_value_at(g, -1.0, np.float32), s, t), r"map values .*, got -1.0 at \[0, 1\]"),
    ("string map", lambda g, s, t: (g.astype(str), s, t), "map must hold numbers 0 and 1, got dtype <U"),
    ("start on obstacle", _start_on_obstacle, "start of agent 1 .* is on an obstacle"),
    ("goal off map", _goal_off_map, "goal of agent 2 .* is off the 10x10 map"),
    ("negative start", _negative_start, "start of agent 0 .* is off the"),
    ("duplicate starts", _duplicate_starts, "starts share cell"),
    ("unreachable goal", _unreachable_goal, "goal .* of agent 0 is unreachable"),
    ("not a triple", lambda g, s, t: (g, s), "must be a .map, starts, goals. triple"),
]


@pytest.mark.parametrize(("label", "corrupt", "message"), MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_case_is_rejected_naming_case_and_problem(
    tmp_path: Path, label: str, corrupt, message: str
) -> None:
    cases = small_cases(seed=1)
    bad = _bad(cases, 3, corrupt)
    path = write_pickle(tmp_path / "bad.pth", [tuple(c) for c in bad])
    with pytest.raises(ValueError, match=f"bad.pth: case 3: {message}"):
        testsets.load(path)
    with pytest.raises(ValueError, match=f"case 3: {message}"):
        testsets.save(tmp_path / "out.pth", bad)


def test_cases_of_different_settings_are_rejected(tmp_path: Path) -> None:
    cases = small_cases(3) + small_cases(1, agents=4)
    with pytest.raises(ValueError, match=r"case 3: map \(10, 10\) and starts \(4, 2\) differ from case 0"):
        testsets.load(write_pickle(tmp_path / "mixed.pth", cases))


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (pickle.dumps({"not": "a list"}), "non-empty list"),
        (pickle.dumps([]), "non-empty list"),
        (b"this is not a pickle", "not a pickled test set"),
        (gzip.compress(b"\x80\x04garbage"), "not a pickled test set"),
        (b"\x1f\x8b truncated gzip", "not a pickled test set"),
        # A pickle that would call os.system: refused before anything runs.
        (pickle.dumps(os.system), "forbidden object"),
    ],
)
def test_non_test_set_files_are_rejected(tmp_path: Path, payload: bytes, message: str) -> None:
    path = tmp_path / "junk.pth"
    path.write_bytes(payload)
    with pytest.raises(ValueError, match=message):
        testsets.load(path)


def test_missing_file_names_the_path(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        testsets.load(tmp_path / "nope.pth")


def test_cli_generate_is_reproducible_and_check_reads_it(tmp_path: Path, capsys) -> None:
    args = ["generate", "--map-size", "12", "--agents", "2", "3", "--cases", "4", "--seed", "5", "--gzip"]
    assert testsets.main(args + ["--out", str(tmp_path / "a")]) == 0
    assert testsets.main(args + ["--out", str(tmp_path / "b")]) == 0
    assert testsets.main(args[:-3] + ["--seed", "6", "--gzip", "--out", str(tmp_path / "c")]) == 0
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert names == ["12length_2agents_0.3density.pth.gz", "12length_3agents_0.3density.pth.gz"]
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
        assert (tmp_path / "a" / name).read_bytes() != (tmp_path / "c" / name).read_bytes()
    cases = testsets.load(tmp_path / "a" / names[1])
    assert len(cases) == 4 and cases[0][0].shape == (12, 12) and cases[0][1].shape == (3, 2)
    capsys.readouterr()
    assert testsets.main(["check", str(tmp_path / "a" / names[0])]) == 0
    out = capsys.readouterr().out
    assert "4 cases, 12x12, 2 agents" in out and "proved unsolvable:" in out


def test_unsolvable_cases_finds_agents_that_must_pass_in_a_dead_end() -> None:
    # An isolated L-shaped corridor (2,0)-(3,0)-(3,1)-(3,2): agent 0 at (3,0) wants (3,1), agent 1 at (3,2)
    # wants (2,0). On a path they cannot pass each other, so no plan exists however long the episode.
    grid = np.ones((4, 4), dtype=np.int64)
    grid[2, 0] = grid[3, 0] = grid[3, 1] = grid[3, 2] = 0
    grid[0, :] = 0  # a second component with a third, free agent
    stuck = (grid, np.array([[3, 0], [3, 2], [0, 0]]), np.array([[3, 1], [2, 0], [0, 3]]))
    passable = (grid, np.array([[3, 0], [3, 2], [0, 0]]), np.array([[2, 0], [3, 1], [0, 3]]))  # no passing
    assert expert.unsolvable_cases([passable, stuck, passable]) == [1]
    assert expert.unsolvable_cases([stuck], max_cells=3) == []  # components over max_cells are not searched


def test_project_sets_hold_the_unsolvable_cases_the_expert_fails() -> None:
    # The expert's only failures on the project's 40x40 sets (success 0.995 at 4 agents, 0.990 at 64).
    for agents, expected in ((4, [148]), (64, [9, 130])):
        cases = testsets.load(DATA_DIR / testsets.testset_filename(40, agents, 0.3, compressed=True))
        assert expert.unsolvable_cases(cases) == expected


def test_cli_errors_are_one_line(tmp_path: Path, capsys) -> None:
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"junk")
    for args in (["check", str(tmp_path / "missing.pth")], ["check", str(junk)]):
        assert testsets.main(args) == 1
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1


@pytest.mark.parametrize(("size", "agents"), PROJECT_SETS)
def test_committed_project_sets(size: int, agents: int) -> None:
    path = DATA_DIR / testsets.testset_filename(size, agents, 0.3, compressed=True)
    cases = testsets.load(path)
    assert len(cases) == 200
    assert all(c[0].shape == (size, size) and c[1].shape == (agents, 2) for c in cases)
    assert abs(np.mean([c[0].mean() for c in cases]) - 0.3) < 0.01
    # Regenerating from the documented seed gives the committed cases (first few, to keep this fast).
    regenerated = testsets.generate(size, agents, 0.3, 3, seed=testsets.PROJECT_SEED)
    assert_same_cases(regenerated, cases[:3])

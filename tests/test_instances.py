"""Tests of dcc_core.data.instances: the random instance generator and the training curriculum."""

from __future__ import annotations

import json
from collections import Counter, deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dcc_core.data.instances import (
    Curriculum,
    CurriculumConfig,
    NoRoomError,
    place_agents,
    random_instance,
    sample_density,
)


def component_of(grid: np.ndarray, start: tuple[int, int]) -> set[tuple[int, int]]:
    seen = {start}
    queue = deque([start])
    while queue:
        x, y = queue.popleft()
        for nxt in ((x - 1, y), (x + 1, y), (x, y - 1), (x, y + 1)):
            inside = 0 <= nxt[0] < grid.shape[0] and 0 <= nxt[1] < grid.shape[1]
            if inside and grid[nxt] == 0 and nxt not in seen:
                seen.add(nxt)
                queue.append(nxt)
    return seen


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 30), st.integers(1, 40), st.sampled_from([None, 0.0, 0.3, 0.45]))
def test_instances_are_valid(seed: int, size: int, agents: int, density: float | None) -> None:
    agents = min(agents, size * size // 8 or 1)
    grid, starts, goals = random_instance(np.random.default_rng(seed), size, agents, density)
    assert grid.shape == (size, size) and starts.shape == goals.shape == (agents, 2)
    assert grid.dtype == starts.dtype == goals.dtype == np.int64
    assert set(np.unique(grid)) <= {0, 1}
    cells = [tuple(c) for c in np.concatenate([starts, goals]).tolist()]
    assert len(set(cells)) == 2 * agents, "the 2n cells must be distinct"
    assert all(grid[c] == 0 for c in cells)
    for start, goal in zip(starts.tolist(), goals.tolist(), strict=True):
        assert tuple(goal) in component_of(grid, tuple(start))


def test_same_seed_same_instance_other_seed_other_instance() -> None:
    first = random_instance(np.random.default_rng(7), 20, 10, 0.3)
    again = random_instance(np.random.default_rng(7), 20, 10, 0.3)
    other = random_instance(np.random.default_rng(8), 20, 10, 0.3)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not all(np.array_equal(a, b) for a, b in zip(first, other, strict=True))


def test_fixed_density_is_respected_on_average() -> None:
    rng = np.random.default_rng(0)
    densities = [random_instance(rng, 40, 4, 0.3)[0].mean() for _ in range(50)]
    assert abs(np.mean(densities) - 0.3) < 0.01


def test_training_density_is_triangular_0_033_05() -> None:
    rng = np.random.default_rng(0)
    samples = np.array([sample_density(rng) for _ in range(20000)])
    assert samples.min() >= 0.0 and samples.max() <= 0.5
    assert abs(samples.mean() - (0.0 + 0.33 + 0.5) / 3) < 0.005
    # The mode sits at 0.33: the bin around it is the fullest.
    counts, edges = np.histogram(samples, bins=10, range=(0, 0.5))
    assert edges[np.argmax(counts)] <= 0.33 < edges[np.argmax(counts) + 1]


def test_agents_spread_over_components_in_proportion_to_their_size() -> None:
    # A wall (column 3) splits a 10x10 map into 30 free cells on the left and 60 on the right; the
    # single free cell (0, 9) walled in by (0, 8) and (1, 9) is too small to take a start and a goal.
    grid = np.zeros((10, 10), dtype=np.int64)
    grid[:, 3] = 1
    grid[0, 8] = grid[1, 9] = 1
    rng = np.random.default_rng(3)
    left = 0
    for _ in range(600):
        starts, goals = place_agents(rng, grid, 1)
        assert (starts[0, 1] < 3) == (goals[0, 1] < 3)
        assert [0, 9] not in starts.tolist() + goals.tolist()
        left += int(starts[0, 1] < 3)
    assert 160 < left < 240  # expected 600 * 30 / 88 = 205


def test_place_agents_runs_out_of_room() -> None:
    grid = np.ones((4, 4), dtype=np.int64)
    grid[0, :3] = 0  # three free cells: room for one agent only
    assert len(place_agents(np.random.default_rng(0), grid, 1)[0]) == 1
    with pytest.raises(NoRoomError, match="no room for agent 1 of 2"):
        place_agents(np.random.default_rng(0), grid, 2)


@pytest.mark.parametrize(
    ("size", "agents", "density", "message"),
    [
        (1, 1, 0.3, "map_size must be >= 2"),
        (10, 0, 0.3, "num_agents must be >= 1"),
        (4, 9, 0.0, "need 18 cells"),
        (10, 2, 1.0, r"density must be in \[0, 1\)"),
        (4, 8, 0.4, "had room for 8 agents"),
    ],
)
def test_bad_arguments_are_rejected(size: int, agents: int, density: float, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        random_instance(np.random.default_rng(0), size, agents, density)


def test_curriculum_unlocks_after_full_window_at_pass_rate() -> None:
    curriculum = Curriculum()
    assert curriculum.settings == [(1, 10)]
    for _ in range(99):
        assert curriculum.report((1, 10), True) == []
    assert curriculum.report((1, 10), True) == [(2, 10), (1, 15)]
    assert curriculum.settings == [(1, 10), (2, 10), (1, 15)]
    # Already unlocked settings are not added twice.
    assert curriculum.report((1, 10), True) == []


def test_curriculum_measures_the_last_100_episodes() -> None:
    curriculum = Curriculum()
    for _ in range(20):
        curriculum.report((1, 10), False)
    # 100 more results, 89 successes: the window holds 89/100 < 0.9.
    results = [False] * 11 + [True] * 89
    unlocked = [curriculum.report((1, 10), r) for r in results]
    assert not any(unlocked)
    assert curriculum.success_rate((1, 10)) == pytest.approx(0.89)
    # One more success pushes out a failure: 90/100 passes.
    assert curriculum.report((1, 10), True) == [(2, 10), (1, 15)]


def test_curriculum_caps_at_16_agents_and_size_40() -> None:
    curriculum = Curriculum(settings=[(16, 35), (15, 40), (16, 40)])
    for setting, expected in (((16, 35), [(16, 40)]), ((15, 40), [(16, 40)]), ((16, 40), [])):
        fresh = Curriculum(settings=[setting])
        for _ in range(99):
            fresh.report(setting, True)
        assert fresh.report(setting, True) == expected
    for _ in range(100):
        assert curriculum.report((16, 40), True) == []


def test_curriculum_samples_uniformly_among_unlocked() -> None:
    curriculum = Curriculum(settings=[(1, 10), (2, 10), (1, 15)])
    rng = np.random.default_rng(0)
    counts = Counter(curriculum.sample(rng) for _ in range(6000))
    assert set(counts) == {(1, 10), (2, 10), (1, 15)}
    assert all(1800 < c < 2200 for c in counts.values())


def test_curriculum_state_round_trips_through_json() -> None:
    curriculum = Curriculum(config=CurriculumConfig(window=10))
    rng = np.random.default_rng(1)
    for _ in range(200):
        setting = curriculum.sample(rng)
        curriculum.report(setting, bool(rng.random() < 0.95))
    assert len(curriculum.settings) > 1
    state = json.loads(json.dumps(curriculum.state_dict()))
    restored = Curriculum.from_state_dict(state)
    assert restored.settings == curriculum.settings
    assert restored.config == curriculum.config
    assert {k: list(v) for k, v in restored.history.items()} == {k: list(v) for k, v in curriculum.history.items()}
    # Both continue identically.
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    for _ in range(50):
        a, b = curriculum.sample(rng_a), restored.sample(rng_b)
        assert a == b
        assert curriculum.report(a, True) == restored.report(b, True)


def test_curriculum_rejects_unknown_setting_and_bad_state() -> None:
    with pytest.raises(ValueError, match="not unlocked"):
        Curriculum().report((3, 10), True)
    with pytest.raises(ValueError, match="malformed curriculum state"):
        Curriculum.from_state_dict({"settings": [[1, 10]]})
    state = Curriculum().state_dict()
    state["history"] = []
    with pytest.raises(ValueError, match="different settings"):
        Curriculum.from_state_dict(state)

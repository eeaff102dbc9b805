"""Which MAPF instance the simulator runs: a test-set case, an instance file, or a seeded random instance.

`dcc-swarm --map` resolves MovingAI maps and scenarios and nav2 map_server maps (`dcc_core.data.maps`) before any
node starts, so a bad file is refused in one line by the launcher, and hands the simulator the result as an
instance file (`.npz` of grid, starts and goals, the format of the simulator's own `instance_path`) with the
cell size and origin as the simulator's `resolution`, `origin_x` and `origin_y` parameters.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dcc_core.data.instances import random_instance


@dataclass(frozen=True)
class SwarmInstance:
    grid: np.ndarray
    starts: np.ndarray
    goals: np.ndarray
    resolution: float = 1.0  # metres per cell, the OccupancyGrid's
    origin: tuple[float, float] = (0.0, 0.0)  # metric (x, y) of cell (0, 0)'s corner


def write_instance_file(path: str | Path, instance: SwarmInstance) -> Path:
    path = Path(path)
    np.savez_compressed(path, grid=instance.grid, starts=instance.starts, goals=instance.goals)
    return path


def read_instance_file(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(grid, starts, goals) of an instance file; ValueError naming the file when it lacks a part or is invalid."""
    from dcc_core.world.mapf import binary_grid, instance_problem

    try:
        with np.load(path, allow_pickle=False) as data:
            grid, starts, goals = (np.asarray(data[key]) for key in ("grid", "starts", "goals"))
        grid = binary_grid(grid)
        if starts.dtype.kind not in "iu" or goals.dtype.kind not in "iu":
            raise ValueError(f"starts and goals must hold integers, got {starts.dtype} and {goals.dtype}")
    except (KeyError, ValueError, OSError) as error:
        raise ValueError(f"instance file {path}: not an .npz of grid, starts and goals ({error})") from None
    starts, goals = starts.astype(np.int64), goals.astype(np.int64)
    problem = instance_problem(grid, starts, goals, all_cells_distinct=False)
    if problem is not None:
        raise ValueError(f"instance file {path}: {problem}")
    return grid, starts, goals


def map_instance(map_path: str | Path, agents: int, seed: int, scen: str | None = None,
                 cell_size: float | None = None, poses: str | None = None) -> SwarmInstance:
    """The instance of `dcc-swarm --map`: a MovingAI `.map` with `--scen` (its first `agents` agents) or
    random agents, or a nav2 map YAML at `cell_size` metres with agents from `poses` (metres) or random."""
    from dcc_core.data import maps

    map_path = Path(map_path)
    if map_path.suffix.lower() in (".yaml", ".yml"):
        if cell_size is None:
            raise ValueError(f"{map_path}: a nav2 map needs --cell-size METRES")
        if scen:
            raise ValueError("--scen goes with a MovingAI .map, not a nav2 map YAML (use --poses)")
        ros_map = maps.read_ros_map(map_path, cell_size)
        starts, goals = (maps.read_poses(poses, ros_map) if poses
                         else maps.random_agents(ros_map.grid, agents, seed))
        return SwarmInstance(ros_map.grid, starts, goals, ros_map.cell_size, ros_map.origin)
    if poses:
        raise ValueError("--poses (metres) goes with a nav2 map YAML, not a MovingAI .map (use --scen)")
    grid = maps.read_movingai_map(map_path)
    if scen:
        grid, starts, goals = maps.scenario_case(grid, maps.read_scenario(scen), agents)
    else:
        starts, goals = maps.random_agents(grid, agents, seed)
    return SwarmInstance(grid, starts, goals, 1.0 if cell_size is None else cell_size)


def load_instance(test_set: str, case: int, map_size: int, num_agents: int, seed: int,
                  density: float, instance_file: str = "") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`instance_file` non-empty: that file; `test_set` non-empty: case `case` of that file; else a random
    instance from `seed`."""
    if instance_file:
        return read_instance_file(instance_file)
    if test_set:
        from dcc_core.data.testsets import load

        if not Path(test_set).exists():
            raise FileNotFoundError(f"test set {test_set} does not exist")
        cases = load(test_set)
        if not 0 <= case < len(cases):
            raise ValueError(f"case {case} out of range: {test_set} holds {len(cases)} cases")
        return cases[case]
    return random_instance(np.random.default_rng(seed), map_size, num_agents, density)

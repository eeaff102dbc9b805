"""Random MAPF instances and the training curriculum of the paper.

Generation follows the authors' implementation: obstacles i.i.d. with the given density (drawn from
triangular(0, 0.33, 0.5) when not given, as in training); each agent picks a connected free component
with probability proportional to its remaining free cells, then a start and a goal uniformly from it,
so every goal is reachable and all 2n cells are distinct. Everything is driven by one
``numpy.random.Generator``, so a seed reproduces an instance exactly.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

TRAIN_DENSITY_TRIANGULAR = (0.0, 0.33, 0.5)  # (left, mode, right)
MAX_MAP_ATTEMPTS = 100


class NoRoomError(ValueError):
    """The map's components of >= 2 free cells cannot take all the agents' starts and goals."""


def sample_density(rng: np.random.Generator) -> float:
    """Obstacle density of a training map: triangular(0, 0.33, 0.5)."""
    left, mode, right = TRAIN_DENSITY_TRIANGULAR
    return float(rng.triangular(left, mode, right))


def random_instance(
    rng: np.random.Generator, map_size: int, num_agents: int, density: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Draw ``(grid (m, m), starts (n, 2), goals (n, 2))`` int64 arrays.

    ``density=None`` draws the density from the training distribution. A map without room for all
    agents (2n cells inside components of >= 2 free cells) is redrawn, up to ``MAX_MAP_ATTEMPTS`` times.
    """
    if map_size < 2:
        raise ValueError(f"map_size must be >= 2, got {map_size}")
    if num_agents < 1:
        raise ValueError(f"num_agents must be >= 1, got {num_agents}")
    if 2 * num_agents > map_size * map_size:
        raise ValueError(
            f"{num_agents} agents need {2 * num_agents} cells, a {map_size}x{map_size} map has fewer"
        )
    if density is not None and not 0.0 <= density < 1.0:
        raise ValueError(f"density must be in [0, 1), got {density}")
    for _ in range(MAX_MAP_ATTEMPTS):
        map_density = sample_density(rng) if density is None else density
        grid = (rng.random((map_size, map_size)) < map_density).astype(np.int64)
        try:
            starts, goals = place_agents(rng, grid, num_agents)
        except NoRoomError:
            continue
        return grid, starts, goals
    raise ValueError(
        f"no {map_size}x{map_size} map with density {density} had room for {num_agents} agents "
        f"in {MAX_MAP_ATTEMPTS} attempts"
    )


def place_agents(rng: np.random.Generator, grid: np.ndarray, num_agents: int) -> tuple[np.ndarray, np.ndarray]:
    """Starts and goals (int64 (n, 2)) on a given map, drawn as the reference does.

    Agent by agent: a component with probability proportional to its remaining free cells (among
    those with >= 2 left), then a start and a goal uniformly from it. Raises ``NoRoomError``.
    """
    labels, num_components = ndimage.label(grid == 0)  # 4-connected free components
    flat_labels = labels.ravel()
    free_cells = np.flatnonzero(flat_labels)
    # Cells of each component in random order; agents take them from the front (sampling without
    # replacement), which is the reference's "random choice, then remove".
    free_cells = free_cells[rng.permutation(len(free_cells))]
    order = np.argsort(flat_labels[free_cells], kind="stable")
    shuffled = free_cells[order]
    sizes = np.bincount(flat_labels[free_cells], minlength=num_components + 1)[1:]
    component_start = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    taken = np.zeros(num_components, dtype=np.int64)
    cells = np.empty((num_agents, 2), dtype=np.int64)  # start and goal flat indices
    for i in range(num_agents):
        remaining = sizes - taken
        room = np.where(remaining >= 2, remaining, 0)
        total = room.sum()
        if total == 0:
            raise NoRoomError(f"no room for agent {i} of {num_agents}: no component has 2 free cells left")
        component = rng.choice(num_components, p=room / total)
        first = component_start[component] + taken[component]
        cells[i] = shuffled[first : first + 2]
        taken[component] += 2
    starts = np.stack(np.unravel_index(cells[:, 0], grid.shape), axis=1).astype(np.int64)
    goals = np.stack(np.unravel_index(cells[:, 1], grid.shape), axis=1).astype(np.int64)
    return starts, goals


@dataclass
class CurriculumConfig:
    start_agents: int = 1
    start_size: int = 10
    max_agents: int = 16
    max_size: int = 40
    size_step: int = 5
    window: int = 100  # episodes of a setting the success rate is measured over
    pass_rate: float = 0.9


Setting = tuple[int, int]  # (agents, map size)


@dataclass
class Curriculum:
    """Unlocks (agents+1, size) and (agents, size+5) once a setting succeeds >= 0.9 over its last 100."""

    config: CurriculumConfig = field(default_factory=CurriculumConfig)
    settings: list[Setting] = field(default_factory=list)
    history: dict[Setting, deque[bool]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.settings:
            self.settings = [(self.config.start_agents, self.config.start_size)]
        for setting in self.settings:
            self.history.setdefault(setting, deque(maxlen=self.config.window))

    def sample(self, rng: np.random.Generator) -> Setting:
        """A setting uniformly among the unlocked ones."""
        return self.settings[int(rng.integers(len(self.settings)))]

    def success_rate(self, setting: Setting) -> float:
        results = self.history[setting]
        return float(np.mean(results)) if results else 0.0

    def report(self, setting: Setting, success: bool) -> list[Setting]:
        """Record an episode's outcome; return the settings it newly unlocked."""
        if setting not in self.history:
            raise ValueError(f"setting {setting} is not unlocked; unlocked: {self.settings}")
        results = self.history[setting]
        results.append(bool(success))
        cfg = self.config
        if len(results) < cfg.window or self.success_rate(setting) < cfg.pass_rate:
            return []
        agents, size = setting
        unlocked = []
        for candidate, allowed in (((agents + 1, size), agents + 1 <= cfg.max_agents),
                                   ((agents, size + cfg.size_step), size + cfg.size_step <= cfg.max_size)):
            if allowed and candidate not in self.history:
                self.settings.append(candidate)
                self.history[candidate] = deque(maxlen=cfg.window)
                unlocked.append(candidate)
        return unlocked

    def state_dict(self) -> dict:
        """Plain-Python state (lists, ints, bools) for checkpoints; inverse of ``from_state_dict``."""
        return {
            "config": vars(self.config).copy(),
            "settings": [list(s) for s in self.settings],
            "history": [[list(s), [bool(r) for r in self.history[s]]] for s in self.settings],
        }

    @classmethod
    def from_state_dict(cls, state: dict) -> Curriculum:
        try:
            config = CurriculumConfig(**state["config"])
            settings = [(int(a), int(s)) for a, s in state["settings"]]
            history = {
                (int(a), int(s)): deque((bool(r) for r in results), maxlen=config.window)
                for (a, s), results in state["history"]
            }
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"malformed curriculum state: {error!r}") from error
        if set(history) != set(settings):
            raise ValueError("malformed curriculum state: history and settings name different settings")
        return cls(config=config, settings=settings, history=history)

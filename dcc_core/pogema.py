"""POGEMA adapter: this project's DCC policy (and its shields) as a POGEMA algorithm, and POGEMA's benchmark runner.

    python -m dcc_core.pogema --policy P --pogema CONFIG.yaml [--shield MODE] [--maps N] --json OUT.json
    dcc-eval --policy P --pogema CONFIG.yaml ...   (the same)

POGEMA (the ``pogema`` extra; docs/running.md) is imported only here and only when used. A benchmark config is one of
the pogema-benchmark repository's suites (``data/pogema/``): its ``environment`` (``collision_system``,
``on_target``, ``max_episode_steps``, ``seed``), the ``map_name`` and ``num_agents`` grid searches, and, where
given, ``scenarios`` (64 start/target pairs per map; n agents take the first n). Maps come from ``maps.yaml``
beside the config, registered with POGEMA's map registry as the benchmark's ``eval.py`` does. The environment
is POGEMA's own (``pogema_v0``), so its collision system moves the agents and its metric wrappers give CSR, ISR,
SoC, makespan (one-shot) and ``avg_throughput`` (lifelong); ``obs_radius`` is 4 (DCC's 9x9 field of view).

Observations. :class:`DCCPogemaAlgorithm` reads the global state POGEMA's ``MAPF`` observations carry (the
obstacle map, every agent's position and target) and builds this project's 6-channel windows with
``MAPFWorld.observe`` on the unpadded map: off-map cells are 0 in every channel, as in the authors' training
code. ``border="obstacle"`` feeds POGEMA's own obstacle windows instead (off-map cells read as obstacles), as
the benchmark's DCC adapter does. Actions go through :data:`TO_POGEMA` (POGEMA's order is stay, up, down, left,
right). A shield (``cs-pibt``, ``distributed``) turns the policy's actions into a joint move with no vertex and
no swap conflict, which POGEMA's ``soft`` collision system then executes unchanged.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dcc_core.planning.shield import SHIELDS, ShieldConfig
from dcc_core.world.grid import ACTIONS, FOV_RADIUS, NUM_ACTIONS
from dcc_core.world.mapf import MAPFWorld

POGEMA_MOVES = ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))  # pogema.GridConfig.MOVES, (row, col)
# Our action a moves by ACTIONS[a]; POGEMA's index of the same displacement.
TO_POGEMA = np.array([POGEMA_MOVES.index(tuple(int(v) for v in ACTIONS[a])) for a in range(NUM_ACTIONS)])
# Not into a venv with Ray: pogema's pydantic 1 breaks it (docs/running.md has the install beside the venv).
INSTALL_HINT = "pip install -e '.[pogema]', or beside the venv: PYTHONPATH=.pogema (docs/running.md)"
BORDERS = ("zero", "obstacle")


def import_pogema():  # noqa: ANN201 - the module object
    """POGEMA, imported on first use (an optional extra); ImportError with the install line if absent."""
    try:
        import pogema
    except ImportError as error:
        raise ImportError(f"the POGEMA adapter needs the pogema package: {INSTALL_HINT}") from error
    return pogema


def parse_map(text: str) -> np.ndarray:
    """A POGEMA map string ('.' free, '#' obstacle, one row per line) as an int64 0/1 grid."""
    rows = [line for line in text.split() if line]
    if not rows or len({len(r) for r in rows}) != 1:
        raise ValueError("map rows must be non-empty and of one length")
    grid = np.array([[0 if c == "." else 1 if c == "#" else -1 for c in r] for r in rows], dtype=np.int64)
    if (grid < 0).any():
        raise ValueError("map symbols must be '.' or '#'")
    return grid


@dataclass
class PogemaSuite:
    """One benchmark config: its environment settings and the (map, agent count) grid it runs."""

    path: Path
    environment: dict
    map_names: list[str]
    agent_counts: list[int]
    maps: dict[str, str]  # name -> map string
    scenarios: dict[str, tuple[list, list]] = field(default_factory=dict)  # map -> (agents_xy, targets_xy)

    @property
    def lifelong(self) -> bool:
        return self.environment.get("on_target") == "restart"


def _grid_search(env: dict, key: str, path: Path) -> list:
    value = env.get(key)
    if isinstance(value, dict):
        value = value.get("grid_search")
    if value is None:
        raise ValueError(f"{path}: environment.{key}: missing")
    return list(value) if isinstance(value, list) else [value]


def load_suite(path: Path, maps_path: Path | None = None, max_maps: int | None = None) -> PogemaSuite:
    """Read a benchmark config and its maps; refuse an unknown map or more agents than a map has free cells,
    in one line naming the file, the entry and the value."""
    import yaml

    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml: the suites' scenarios are large
    path = Path(path)
    config = yaml.load(path.read_text(), Loader=loader)
    if not isinstance(config, dict) or not isinstance(config.get("environment"), dict):
        raise ValueError(f"{path}: not a POGEMA benchmark config (no 'environment' mapping)")
    env = config["environment"]
    maps_path = Path(maps_path) if maps_path is not None else path.with_name("maps.yaml")
    maps = yaml.load(maps_path.read_text(), Loader=loader)
    if not isinstance(maps, dict):
        raise ValueError(f"{maps_path}: not a map registry (a mapping of name to map string)")
    map_names = _grid_search(env, "map_name", path)
    agent_counts = _grid_search(env, "num_agents", path)
    for k, name in enumerate(map_names):
        if name not in maps:
            raise ValueError(f"{path}: environment.map_name[{k}]: unknown map {name!r} (not in {maps_path})")
    if max_maps is not None:
        map_names = map_names[:max_maps]
    scenarios = {}
    for scen in (config.get("scenarios") or {}).values():
        if scen.get("map_name") in map_names:
            scenarios[scen["map_name"]] = (scen["agents_xy"], scen["targets_xy"])
    for name in map_names:
        free = int((parse_map(maps[name]) == 0).sum())
        for k, n in enumerate(agent_counts):
            if not isinstance(n, int) or n < 1:
                raise ValueError(f"{path}: environment.num_agents[{k}]: expected a positive integer, got {n!r}")
            if n > free:
                raise ValueError(f"{path}: environment.num_agents[{k}]: {n} agents exceed the {free} free cells "
                                 f"of map {name!r}")
            if name in scenarios and n > len(scenarios[name][0]):
                raise ValueError(f"{path}: environment.num_agents[{k}]: {n} agents exceed the "
                                 f"{len(scenarios[name][0])} pairs of the scenario for map {name!r}")
    return PogemaSuite(path, env, map_names, [int(n) for n in agent_counts], maps, scenarios)


class DCCPogemaAlgorithm:
    """A POGEMA algorithm (``act(observations) -> actions``, ``reset_states()``), as the benchmark's
    ``ToolboxRegistry.register_algorithm`` expects, for observations of type ``MAPF`` with ``obs_radius`` 4."""

    def __init__(self, policy_path: str | Path, shield: ShieldConfig | None = None, comm_mode: str | None = None,
                 border: str = "zero") -> None:
        import torch

        from dcc_core.policy import configure_determinism, load_any_policy

        if border not in BORDERS:
            raise ValueError(f"border must be one of {', '.join(BORDERS)}, got {border!r}")
        configure_determinism(1)
        self._torch = torch
        self.policy = load_any_policy(str(policy_path), comm_mode or "dcc")
        self.comm_mode = comm_mode or str(self.policy.comm_mode)
        self.shield_config = shield if shield is not None and shield.name != "none" else None
        self.border = border
        self.reset_states()

    def reset_states(self) -> None:
        self.world: MAPFWorld | None = None
        self.shield = None
        self.hidden = None
        self.requests = 0  # request pairs this episode (the paper's communication count)
        self.shield_changes = 0
        self._offset = 0

    def _start(self, observations: Sequence[dict]) -> None:
        radius = len(observations[0]["obstacles"]) // 2
        if radius != FOV_RADIUS:
            raise ValueError(f"DCC needs obs_radius {FOV_RADIUS} (a 9x9 field of view), got {radius}")
        self._offset = radius  # POGEMA pads its map with obs_radius cells on every side
        padded = np.asarray(observations[0]["global_obstacles"])
        grid = padded[radius:-radius, radius:-radius].astype(np.int64)
        positions, targets = self._state(observations)
        self.world = MAPFWorld(grid, positions, targets, max_steps=1 << 30)
        if self.shield_config is not None:
            self.shield = self.shield_config.make(self.world.grid, self.world.goals, self.world.goal_distances)
        self.hidden = self._torch.zeros(len(observations), int(self.policy.hidden_size))

    def _state(self, observations: Sequence[dict]) -> tuple[np.ndarray, np.ndarray]:
        positions = np.array([o["global_xy"] for o in observations], dtype=np.int64) - self._offset
        targets = np.array([o["global_target_xy"] for o in observations], dtype=np.int64) - self._offset
        return positions, targets

    def act(self, observations: Sequence[dict], rewards: object = None, dones: object = None, info: object = None,
            skip_agents: object = None) -> list[int]:
        torch = self._torch
        if self.world is None:
            self._start(observations)
        world = self.world
        assert world is not None
        positions, targets = self._state(observations)
        changed = (targets != world.goals).any(axis=1)
        if changed.any():  # lifelong: POGEMA handed out new targets
            world.set_goals(targets)
            if self.shield is not None:
                self.shield.retarget(world.goals, world.goal_distances, changed)
        world.set_positions(positions)
        obs, last_action = world.observe()
        if self.border == "obstacle":
            obs = obs.copy()
            obs[:, 1] = np.array([o["obstacles"] for o in observations]) != 0
        inputs = (torch.from_numpy(obs).float(), torch.from_numpy(last_action), torch.from_numpy(world.positions),
                  self.hidden, self.comm_mode)
        with torch.inference_mode():
            actions, q, requests, self.hidden = self.policy.step_batched(*inputs)
        actions = actions.numpy().astype(np.int64)
        self.requests += int(requests.shape[0])
        if self.shield is not None:
            extra = {"fov": obs} if self.shield_config.name == "distributed" else {}
            shielded = self.shield(world.positions, q.numpy(), actions, **extra)
            self.shield_changes += int((shielded != actions).sum())
            actions = shielded
        world.last_actions = actions.copy()  # the next observation's previous-action one-hot
        return TO_POGEMA[actions].tolist()


def grid_config(suite: PogemaSuite, map_name: str, num_agents: int):  # noqa: ANN201 - a pogema.GridConfig
    """POGEMA's GridConfig for one (map, agent count) of the suite, as the benchmark builds it."""
    pogema = import_pogema()
    from pogema.grid_registry import RegisteredGrid, in_registry

    if not in_registry(map_name):
        RegisteredGrid(name=map_name, grid_str=suite.maps[map_name])
    settings = {k: v for k, v in suite.environment.items()
                if k not in ("name", "with_animation", "map_name", "num_agents", "obs_radius")}
    if map_name in suite.scenarios:
        agents_xy, targets_xy = suite.scenarios[map_name]
        settings.update(agents_xy=[list(map(int, p)) for p in agents_xy[:num_agents]],
                        targets_xy=[[list(map(int, p)) for p in seq] for seq in targets_xy[:num_agents]]
                        if suite.lifelong else [list(map(int, p)) for p in targets_xy[:num_agents]])
    return pogema.GridConfig(**settings, map=suite.maps[map_name], map_name=map_name, num_agents=num_agents,
                             obs_radius=FOV_RADIUS)


def run_episode(algorithm: DCCPogemaAlgorithm, config) -> dict:  # noqa: ANN001 - a pogema.GridConfig
    """One POGEMA episode; its metrics as POGEMA's wrappers report them, plus our ``requests``."""
    pogema = import_pogema()
    from pogema.wrappers.metrics import AgentsDensityWrapper

    env = AgentsDensityWrapper(pogema.pogema_v0(grid_config=config))
    observations, _ = env.reset(seed=config.seed)
    algorithm.reset_states()
    started = time.perf_counter()
    metrics: dict = {}
    while True:
        observations, _, terminated, truncated, infos = env.step(algorithm.act(observations))
        metrics.update(infos[0].get("metrics", {}))
        if all(terminated) or all(truncated):
            break
    metrics["runtime"] = time.perf_counter() - started
    metrics["requests"] = algorithm.requests
    metrics["shield_changes"] = algorithm.shield_changes
    return metrics


def run_suite(policy: str | Path, suite: PogemaSuite, shield: ShieldConfig | None = None, border: str = "zero",
              algorithm_name: str | None = None, progress: bool = True) -> list[dict]:
    """Every (map, agent count) of the suite: records in the benchmark's raw-data shape."""
    from tqdm import tqdm

    algorithm = DCCPogemaAlgorithm(policy, shield, border=border)
    name = algorithm_name or ("DCC-ours" if shield is None or shield.name == "none" else f"DCC-ours+{shield.name}")
    records = []
    runs = [(m, n) for n in suite.agent_counts for m in suite.map_names]
    for map_name, n in tqdm(runs, desc=f"pogema {suite.path.stem}", unit="episode", disable=not progress):
        metrics = run_episode(algorithm, grid_config(suite, map_name, n))
        records.append({"metrics": metrics, "env_grid_search": {"num_agents": n, "map_name": map_name},
                        "algorithm": name})
    return records


def summary_table(records: Sequence[dict], keys: Sequence[str] = ("CSR", "ISR", "SoC", "makespan", "requests"),
                  ) -> str:
    """Means per algorithm and agent count (a markdown table)."""
    groups: dict[tuple[str, int], list[dict]] = {}
    for r in records:
        groups.setdefault((r["algorithm"], r["env_grid_search"]["num_agents"]), []).append(r["metrics"])
    present = [k for k in keys if any(k in m for ms in groups.values() for m in ms)]
    lines = ["| algorithm | agents | maps | " + " | ".join(present) + " |", "|---|---|---|" + "---|" * len(present)]
    for (name, n), ms in sorted(groups.items()):
        cells = [f"{np.mean([m[k] for m in ms if k in m]):.3f}" for k in present]
        lines.append(f"| {name} | {n} | {len(ms)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pogema", type=Path, help="a POGEMA benchmark config (.yaml; maps.yaml beside it)")
    parser.add_argument("--pogema-maps", type=Path, help="the map registry file (default maps.yaml beside the config)")
    parser.add_argument("--maps", type=int, help="with --pogema: only the first N maps of the config")
    parser.add_argument("--pogema-border", choices=BORDERS, default="zero",
                        help="off-map cells in the obstacle channel: zero (the authors' training, default) or "
                             "obstacle (POGEMA's windows, as the benchmark's DCC adapter)")
    parser.add_argument("--algorithm-name", help="the records' algorithm name (default DCC-ours[+shield])")


def run_cli(args: argparse.Namespace, shield: ShieldConfig) -> int:
    """``--pogema`` of dcc-eval and of ``python -m dcc_core.pogema``."""
    try:
        if args.maps is not None and args.maps < 1:
            raise ValueError(f"--maps must be a positive integer, got {args.maps}")
        suite = load_suite(args.pogema, args.pogema_maps, args.maps)
        records = run_suite(args.policy, suite, shield, args.pogema_border, args.algorithm_name,
                            not getattr(args, "no_progress", False))
    except (ValueError, OSError, ImportError) as error:
        message = f"{error.filename}: {error.strerror}" if isinstance(error, OSError) and error.strerror else error
        print(f"dcc-eval: error: {message}", file=sys.stderr)
        return 1
    keys = ("avg_throughput", "requests") if suite.lifelong else ("CSR", "ISR", "SoC", "makespan", "requests")
    print(summary_table(records, keys), end="")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(records, indent=1) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dcc_core.pogema", description=__doc__.split("\n")[0])
    parser.add_argument("--policy", required=True, help="a policy file (or the authors' state_dict)")
    parser.add_argument("--shield", choices=SHIELDS, default="none")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--no-progress", action="store_true")
    add_arguments(parser)
    args = parser.parse_args(argv)
    if args.pogema is None:
        parser.error("--pogema CONFIG.yaml is required")
    return run_cli(args, ShieldConfig(args.shield))


__all__ = ["TO_POGEMA", "DCCPogemaAlgorithm", "PogemaSuite", "grid_config", "load_suite", "run_episode",
           "run_suite", "summary_table"]

if __name__ == "__main__":
    raise SystemExit(main())

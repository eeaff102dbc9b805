"""Test sets in the published format: a pickled list of ``(map, starts, goals)`` arrays.

Files are named ``{m}length_{n}agents_{d}density.pth``; a ``.gz`` suffix means the same pickle,
gzip-compressed (how this repository stores its own sets). ``load`` reads both, validates every case and
returns int64 arrays; unpickling only admits numpy arrays, so a file cannot run code. A map may hold any
integer, bool or real dtype whose values are exactly 0 and 1 (in the authors' files 199 of the 200 maps
of a set are float32), and may be rectangular (scenarios converted by ``dcc_core.data.maps``). Starts must be
distinct and goals distinct; a goal on another agent's start is allowed, as in the world and in MovingAI
scenarios (the project's generator never draws one).

    python -m dcc_core.data.testsets generate --map-size 40 --agents 4 8 --density 0.3 --cases 200 \\
        --seed 40 --out data/testsets --gzip
    python -m dcc_core.data.testsets check data/testsets/*.pth*
"""

from __future__ import annotations

import argparse
import gzip
import io
import pickle
import re
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dcc_core.data.instances import random_instance
from dcc_core.world.mapf import binary_grid, instance_problem

Case = tuple[np.ndarray, np.ndarray, np.ndarray]
GZIP_MAGIC = b"\x1f\x8b"
PROJECT_SEED = 2022  # the seed of the sets in data/testsets (see its README.md)
PICKLE_PROTOCOL = 4  # readable by every Python 3 the published files target
_NAME_PATTERN = re.compile(r"(\d+)length_(\d+)agents_([0-9.]+)density\.pth(\.gz)?$")

# Everything a pickled list of numpy arrays needs, under numpy 1.x (numpy.core) and 2.x (numpy._core).
_ALLOWED_GLOBALS = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy._core.numeric", "_frombuffer"),
    ("_codecs", "encode"),
}


class _ArrayUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> object:
        if module.startswith("numpy.core."):  # files written by numpy 1.x
            module = "numpy._core." + module.removeprefix("numpy.core.")
        if (module, name) not in _ALLOWED_GLOBALS:
            raise pickle.UnpicklingError(f"forbidden object {module}.{name} (a test set holds only arrays)")
        return super().find_class(module, name)


def testset_filename(map_size: int, num_agents: int, density: float, compressed: bool = False) -> str:
    """``40length_16agents_0.3density.pth`` (plus ``.gz`` when compressed)."""
    return f"{map_size}length_{num_agents}agents_{density:g}density.pth" + (".gz" if compressed else "")


def parse_testset_filename(path: str | Path) -> tuple[int, int, float] | None:
    """(map size, agents, density) from a file name in the published pattern, else None."""
    match = _NAME_PATTERN.search(Path(path).name)
    if match is None:
        return None
    return int(match.group(1)), int(match.group(2)), float(match.group(3))


def _as_int_array(value: object, what: str) -> np.ndarray:
    array = np.asarray(value)
    if array.dtype.kind not in "iu":
        raise ValueError(f"{what} must hold integers, got dtype {array.dtype}")
    return array.astype(np.int64)


def _as_map(value: object) -> np.ndarray:
    array = np.asarray(value)
    if array.ndim != 2:  # before the values, so a wrong shape is named as such
        raise ValueError(f"map must be a 2-D array, got shape {array.shape}")
    return binary_grid(array)  # the published float32 maps become int64 here, at the load boundary


def validate_cases(cases: object) -> list[Case]:
    """Check a list of cases and return it as int64 arrays; ValueError naming the case and the problem."""
    if not isinstance(cases, (list, tuple)) or len(cases) == 0:
        raise ValueError(f"a test set must be a non-empty list of (map, starts, goals), got {type(cases).__name__}")
    checked: list[Case] = []
    for index, case in enumerate(cases):
        try:
            if not isinstance(case, (list, tuple)) or len(case) != 3:
                raise ValueError("must be a (map, starts, goals) triple")
            grid = _as_map(case[0])
            starts = _as_int_array(case[1], "starts")
            goals = _as_int_array(case[2], "goals")
            problem = instance_problem(grid, starts, goals, all_cells_distinct=False)
            if problem is not None:
                raise ValueError(problem)
            # A file is one setting (one map size, one agent count), as its name says.
            if checked and (grid.shape != checked[0][0].shape or starts.shape != checked[0][1].shape):
                raise ValueError(
                    f"map {grid.shape} and starts {starts.shape} differ from case 0's "
                    f"{checked[0][0].shape} and {checked[0][1].shape}"
                )
        except ValueError as error:
            raise ValueError(f"case {index}: {error}") from None
        checked.append((grid, starts, goals))
    return checked


def load(path: str | Path) -> list[Case]:
    """Read and validate a test set (plain or gzip-compressed pickle)."""
    path = Path(path)
    raw = path.read_bytes()  # FileNotFoundError names the path
    try:
        if raw[:2] == GZIP_MAGIC:
            raw = gzip.decompress(raw)
        cases = _ArrayUnpickler(io.BytesIO(raw)).load()
    except (pickle.UnpicklingError, EOFError, OSError, ValueError, TypeError, AttributeError) as error:
        raise ValueError(f"{path}: not a pickled test set ({error})") from None
    try:
        return validate_cases(cases)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


def save(path: str | Path, cases: Sequence[Case]) -> Path:
    """Validate and write ``cases``; gzip-compressed (reproducible bytes) when the name ends in ``.gz``."""
    path = Path(path)
    checked = validate_cases(list(cases))
    payload = pickle.dumps([tuple(case) for case in checked], protocol=PICKLE_PROTOCOL)
    if path.suffix == ".gz":
        # mtime=0 keeps the bytes a function of the content, so regenerating does not churn git.
        payload = gzip.compress(payload, compresslevel=9, mtime=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(payload)
    return path


def generate(map_size: int, num_agents: int, density: float, num_cases: int, seed: int) -> list[Case]:
    """``num_cases`` instances from ``SeedSequence([seed, map_size, num_agents])``: each file its own stream."""
    if num_cases < 1:
        raise ValueError(f"cases must be >= 1, got {num_cases}")
    rng = np.random.default_rng([seed, map_size, num_agents])
    return [random_instance(rng, map_size, num_agents, density) for _ in range(num_cases)]


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dcc_core.data.testsets", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    gen = commands.add_parser("generate", help="write test sets in the published format")
    gen.add_argument("--map-size", type=_positive, required=True)
    gen.add_argument("--agents", type=_positive, nargs="+", required=True)
    gen.add_argument("--density", type=float, default=0.3)
    gen.add_argument("--cases", type=_positive, default=200)
    gen.add_argument("--seed", type=int, required=True)
    gen.add_argument("--out", type=Path, required=True)
    gen.add_argument("--gzip", action="store_true", help="write .pth.gz (gzip-compressed pickle)")
    check = commands.add_parser("check", help="validate test-set files and print what they hold, with the "
                                "cases proved unsolvable (dcc_core.planning.expert.unsolvable_cases)")
    check.add_argument("files", type=Path, nargs="+")
    args = parser.parse_args(argv)
    from dcc_core.planning.expert import unsolvable_cases  # the tool uses the planner; reading a set does not
    try:
        if args.command == "generate":
            for num_agents in args.agents:
                cases = generate(args.map_size, num_agents, args.density, args.cases, args.seed)
                name = testset_filename(args.map_size, num_agents, args.density, compressed=args.gzip)
                written = save(args.out / name, cases)
                print(f"{written}: {len(cases)} cases, {written.stat().st_size / 1024:.0f} KiB")
        else:
            for path in args.files:
                cases = load(path)
                grid, starts, _ = cases[0]
                density = np.mean([case[0].mean() for case in cases])
                print(f"{path}: {len(cases)} cases, {grid.shape[0]}x{grid.shape[1]}, {len(starts)} agents, "
                      f"obstacle density {density:.3f}, proved unsolvable: {unsolvable_cases(cases) or 'none'}")
    except (OSError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Maps and instances from outside the project: MovingAI benchmarks and nav2 map_server maps.

**MovingAI** (Stern et al., SoCS 2019; movingai.com/benchmarks/mapf): a ``.map`` file (``type octile``,
``height H``, ``width W``, ``map``, then H rows of W characters; ``.``, ``G`` and ``S`` free, ``@``, ``O``, ``T``
and ``W`` blocked) and ``.scen`` files (``version 1``, then rows ``bucket map width height start_x start_y
goal_x goal_y optimal_length``, x the column and y the row, counted from the top-left). The convention is
to run the first N agents of each scenario for increasing N. Cell (x, y) of this project is (row, column),
so a scenario's (x, y) is our (y, x). Files are read as published (tabs or spaces, CRLF line ends).

**nav2 map_server** maps: a YAML file (``image``, ``resolution``, ``origin``, ``negate``,
``occupied_thresh``, ``free_thresh``, optional ``mode``: trinary, scale or raw) beside a PGM or PNG. Each pixel
gets the occupancy value map_server would publish (0 free, 100 occupied, -1 unknown, scale/raw values in
between); a grid cell of ``cell_size`` metres (a whole multiple of the resolution) is blocked unless every
one of its pixels is free (value 0). Grid row 0 is the image's bottom row (map_server's flip), and the
origin is kept, so a pose (X, Y) lies in cell (floor((Y - origin_y) / cell_size), floor((X - origin_x) /
cell_size)), exactly as the simulator's ``nav_msgs/OccupancyGrid`` says. Pixels beyond the last whole cell
(the image's right and top edges) are left out.

Every refusal is one ``ValueError`` line naming the file, the line or agent, and the offending value.

    python -m dcc_core.data.maps convert --map random-32-32-20.map --scen random-32-32-20-random-*.scen \\
        --agents 16 --out out/random-32-32-20_16agents.pth      # one case per scenario: its first 16 agents
    python -m dcc_core.data.maps convert --test-set data/testsets/40length_8agents_0.3density.pth.gz --out out/movingai
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dcc_core.world.mapf import instance_problem

Case = tuple[np.ndarray, np.ndarray, np.ndarray]
FREE_CHARS = frozenset(".GS")
BLOCKED_CHARS = frozenset("@OTW")
SCEN_FIELDS = 9


# --- MovingAI .map ------------------------------------------------------------------------------------
def parse_movingai_map(text: str, source: str = "map") -> np.ndarray:
    """The int64 (H, W) grid (1 blocked) of a ``.map`` file's text; ValueError naming the line otherwise."""
    lines = text.splitlines()
    header: dict[str, str] = {}
    row = 0
    while row < len(lines) and lines[row].strip().lower() != "map":
        words = lines[row].split()
        if words:
            if len(words) != 2 or words[0].lower() not in ("type", "height", "width") or words[0].lower() in header:
                raise ValueError(f"{source}:{row + 1}: malformed header line {lines[row].strip()!r} "
                                 "(expected 'type octile', 'height H', 'width W', then 'map')")
            header[words[0].lower()] = words[1]
        row += 1
    missing = [key for key in ("type", "height", "width") if key not in header]
    if missing or row == len(lines):
        raise ValueError(f"{source}: malformed header: missing {', '.join(missing + ['map'] * (row == len(lines)))}")
    try:
        height, width = int(header["height"]), int(header["width"])
    except ValueError:
        raise ValueError(f"{source}: malformed header: height {header['height']!r} and width {header['width']!r} "
                         "must be integers") from None
    if height < 1 or width < 1:
        raise ValueError(f"{source}: malformed header: a {width}x{height} map (width x height) is empty")
    body = [line.rstrip() for line in lines[row + 1:]]
    while body and not body[-1]:
        body.pop()
    if len(body) != height:
        raise ValueError(f"{source}: the header says height {height}, the map has {len(body)} rows")
    grid = np.zeros((height, width), dtype=np.int64)
    for y, line in enumerate(body):
        line_no = row + 2 + y
        if len(line) != width:
            raise ValueError(f"{source}:{line_no}: map row {y} has {len(line)} cells, the header says width {width}")
        for x, char in enumerate(line):
            if char in BLOCKED_CHARS:
                grid[y, x] = 1
            elif char not in FREE_CHARS:
                raise ValueError(f"{source}:{line_no}: unknown terrain {char!r} at x={x}, y={y} "
                                 "(free: . G S; blocked: @ O T W)")
    return grid


def read_movingai_map(path: str | Path) -> np.ndarray:
    path = Path(path)
    return parse_movingai_map(path.read_text(errors="replace"), str(path))


def format_movingai_map(grid: np.ndarray) -> str:
    rows = ["".join("@" if cell else "." for cell in row) for row in np.asarray(grid).tolist()]
    return f"type octile\nheight {grid.shape[0]}\nwidth {grid.shape[1]}\nmap\n" + "\n".join(rows) + "\n"


# --- MovingAI .scen -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scenario:
    """The agents of a ``.scen`` file, in file order; cells as (row, column) = the file's (y, x)."""

    source: str
    map_names: list[str]
    sizes: np.ndarray  # int64 (k, 2): the (width, height) each row was written for
    starts: np.ndarray  # int64 (k, 2)
    goals: np.ndarray  # int64 (k, 2)
    optimal: np.ndarray  # float64 (k,)
    lines: list[int]  # 1-based line of each agent in the file

    def __len__(self) -> int:
        return len(self.starts)


def parse_scenario(text: str, source: str = "scen") -> Scenario:
    lines = text.splitlines()
    first = next((i for i, line in enumerate(lines) if line.strip()), None)
    if first is None or lines[first].split() not in (["version", "1"], ["version", "1.0"]):
        got = lines[first].strip() if first is not None else "an empty file"
        raise ValueError(f"{source}:{(first or 0) + 1}: malformed header {got!r} (expected 'version 1')")
    names, numbers, line_numbers = [], [], []
    for i in range(first + 1, len(lines)):
        line = lines[i].strip()
        if not line:
            continue
        fields = line.split("\t") if line.count("\t") == SCEN_FIELDS - 1 else line.split()
        if len(fields) != SCEN_FIELDS:
            raise ValueError(f"{source}:{i + 1}: expected {SCEN_FIELDS} fields (bucket map width height start_x "
                             f"start_y goal_x goal_y optimal_length), got {len(fields)}")
        try:
            values = [int(v) for v in fields[2:8]] + [float(fields[8])]
            int(fields[0])
        except ValueError:
            raise ValueError(f"{source}:{i + 1}: bucket, width, height and the coordinates must be integers and "
                             f"the optimal length a number, got {line!r}") from None
        names.append(fields[1].strip())
        numbers.append(values)
        line_numbers.append(i + 1)
    if not numbers:
        raise ValueError(f"{source}: no agents after the header")
    table = np.array([row[:6] for row in numbers], dtype=np.int64)
    return Scenario(source=source, map_names=names, sizes=table[:, 0:2],
                    starts=table[:, [3, 2]], goals=table[:, [5, 4]],
                    optimal=np.array([row[6] for row in numbers], dtype=np.float64), lines=line_numbers)


def read_scenario(path: str | Path) -> Scenario:
    path = Path(path)
    return parse_scenario(path.read_text(errors="replace"), str(path))


def format_scenario(map_name: str, grid: np.ndarray, starts: np.ndarray, goals: np.ndarray) -> str:
    """``version 1`` rows; the optimal length is the 4-connected shortest path, the bucket its quarter."""
    from dcc_core.world.grid import distance_maps

    dist = distance_maps(grid, goals)
    height, width = grid.shape
    rows = ["version 1"]
    for i, (start, goal) in enumerate(zip(np.asarray(starts).tolist(), np.asarray(goals).tolist(), strict=True)):
        length = int(dist[i, start[0], start[1]])
        rows.append(f"{length // 4}\t{map_name}\t{width}\t{height}\t{start[1]}\t{start[0]}\t{goal[1]}\t{goal[0]}"
                    f"\t{length}")
    return "\n".join(rows) + "\n"


def check_agents(grid: np.ndarray, starts: np.ndarray, goals: np.ndarray, source: str, where: Callable[[int], str],
                 cell: Callable[[np.ndarray], str]) -> None:
    """One-line ValueError for a start or goal off the map or blocked, two agents sharing a start or a goal, or
    an unreachable goal. ``where(i)`` names agent i for the user (a file line), ``cell`` a cell in their units."""
    rows, cols = grid.shape
    for kind, cells in (("start", starts), ("goal", goals)):
        for i, (r, c) in enumerate(cells.tolist()):
            if not (0 <= r < rows and 0 <= c < cols):
                raise ValueError(f"{where(i)}: {kind} {cell(cells[i])} is off the {cols}x{rows} map (width x height)")
            if grid[r, c]:
                raise ValueError(f"{where(i)}: {kind} {cell(cells[i])} is on a blocked cell")
        seen: dict[tuple[int, int], int] = {}
        for i, key in enumerate(map(tuple, cells.tolist())):
            if key in seen:
                raise ValueError(f"{where(i)}: agents {seen[key]} and {i} share the {kind} {cell(cells[i])}")
            seen[key] = i
    problem = instance_problem(grid, starts, goals, all_cells_distinct=False)
    if problem is not None:  # what is left: a goal in another connected component than its start
        raise ValueError(f"{source}: {problem}")


def scenario_case(grid: np.ndarray, scenario: Scenario, num_agents: int) -> Case:
    """The instance of the scenario's first ``num_agents`` agents on ``grid``."""
    if not 1 <= num_agents <= len(scenario):
        raise ValueError(f"{scenario.source}: holds {len(scenario)} agents, asked for the first {num_agents}")
    height, width = grid.shape
    sizes = scenario.sizes[:num_agents]
    wrong = np.flatnonzero((sizes != (width, height)).any(axis=1))
    if len(wrong):
        i = int(wrong[0])
        raise ValueError(f"{scenario.source}:{scenario.lines[i]}: written for a {sizes[i, 0]}x{sizes[i, 1]} map "
                         f"(width x height), the map is {width}x{height}")
    starts, goals = scenario.starts[:num_agents].copy(), scenario.goals[:num_agents].copy()
    check_agents(grid, starts, goals, scenario.source, lambda i: f"{scenario.source}:{scenario.lines[i]} (agent {i})",
                 lambda c: f"(x={int(c[1])}, y={int(c[0])})")
    return grid.copy(), starts, goals


def scenario_cases(map_path: str | Path, scen_paths: Sequence[str | Path], num_agents: int) -> list[Case]:
    """One case per scenario file: its first ``num_agents`` agents on the map."""
    grid = read_movingai_map(map_path)
    return [scenario_case(grid, read_scenario(path), num_agents) for path in scen_paths]


# --- nav2 map_server maps -----------------------------------------------------------------------------
@dataclass(frozen=True)
class RosMap:
    """A nav2 map as a grid world: ``grid`` cells of ``cell_size`` metres from ``origin`` (x, y) of cell (0, 0)."""

    grid: np.ndarray
    cell_size: float
    origin: tuple[float, float]
    source: str

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """The (row, column) holding the point (X, Y) in metres (it may lie off the grid)."""
        return (math.floor((y - self.origin[1]) / self.cell_size), math.floor((x - self.origin[0]) / self.cell_size))

    def center_of(self, cell: Sequence[int]) -> tuple[float, float]:
        return (self.origin[0] + (cell[1] + 0.5) * self.cell_size, self.origin[1] + (cell[0] + 0.5) * self.cell_size)


def map_server_values(pixels: np.ndarray, negate: bool, mode: str, occupied_thresh: float,
                      free_thresh: float) -> np.ndarray:
    """int8 occupancy of each pixel, as nav2_map_server's ``loadMapFromFile`` computes it.

    ``pixels`` is uint8 (h, w, 3) RGB or (h, w, 4) RGBA; the shade is the channels' mean (in trinary mode alpha
    counts as a channel, as opacity; in scale mode a pixel not fully opaque is unknown)."""
    channels = pixels.astype(np.float64)
    alpha = channels[..., 3] if pixels.shape[-1] == 4 else None
    colour = channels[..., :3] if mode != "trinary" or alpha is None else channels
    shade = colour.mean(axis=-1) / 255.0
    occ = shade if negate else 1.0 - shade
    values = np.full(shade.shape, -1, dtype=np.int16)
    if mode == "raw":
        percent = np.rint(shade * 255.0)
        inside = (percent >= 0) & (percent <= 100)
        values[inside] = percent[inside].astype(np.int16)
        return values.astype(np.int8)
    occupied, free = occ > occupied_thresh, occ < free_thresh
    values[occupied] = 100
    values[free] = 0
    if mode == "scale":
        between = ~occupied & ~free
        values[between] = np.rint((occ[between] - free_thresh) / (occupied_thresh - free_thresh) * 100.0)
        if alpha is not None:
            values[alpha < 255] = -1
    return values.astype(np.int8)


def _yaml_number(doc: dict, key: str, source: str) -> float:
    if key not in doc:
        raise ValueError(f"{source}: missing key {key!r} (map_server needs image, resolution, origin, negate, "
                         "occupied_thresh and free_thresh)")
    value = doc[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{source}: {key} must be a number, got {value!r}")
    return float(value)


def read_ros_map(yaml_path: str | Path, cell_size: float) -> RosMap:
    """The grid world of a map_server YAML map at ``cell_size`` metres per cell."""
    import yaml
    from PIL import Image, UnidentifiedImageError

    yaml_path = Path(yaml_path)
    source = str(yaml_path)
    try:
        doc = yaml.safe_load(yaml_path.read_text())
    except yaml.YAMLError as error:
        raise ValueError(f"{source}: not YAML ({str(error).splitlines()[0]})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("image"), str):
        raise ValueError(f"{source}: a map_server YAML needs an 'image' file name")
    resolution = _yaml_number(doc, "resolution", source)
    negate = _yaml_number(doc, "negate", source)
    occupied_thresh = _yaml_number(doc, "occupied_thresh", source)
    free_thresh = _yaml_number(doc, "free_thresh", source)
    mode = str(doc.get("mode", "trinary")).lower()
    origin = doc.get("origin")
    if resolution <= 0:
        raise ValueError(f"{source}: resolution must be > 0, got {resolution}")
    if mode not in ("trinary", "scale", "raw"):
        raise ValueError(f"{source}: mode must be trinary, scale or raw, got {doc.get('mode')!r}")
    if negate not in (0, 1):
        raise ValueError(f"{source}: negate must be 0 or 1, got {doc['negate']!r}")
    if not 0 <= free_thresh < occupied_thresh <= 1:
        raise ValueError(f"{source}: thresholds must satisfy 0 <= free_thresh < occupied_thresh <= 1, "
                         f"got {free_thresh} and {occupied_thresh}")
    if (not isinstance(origin, list) or len(origin) != 3
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in origin)):
        raise ValueError(f"{source}: origin must be [x, y, yaw] in metres and radians, got {origin!r}")
    if origin[2] != 0:
        raise ValueError(f"{source}: origin yaw must be 0 (a rotated map has no axis-aligned cells), got {origin[2]}")
    if not (math.isfinite(cell_size) and cell_size > 0):
        raise ValueError(f"cell size must be a positive number of metres, got {cell_size}")
    per_cell = cell_size / resolution
    pixels_per_cell = round(per_cell)
    if pixels_per_cell < 1 or abs(per_cell - pixels_per_cell) > 1e-6 * per_cell:
        raise ValueError(f"cell size {cell_size} m is not a whole multiple of {source}'s resolution {resolution} m "
                         f"({per_cell:.4g} pixels)")
    image_path = Path(doc["image"]) if Path(doc["image"]).is_absolute() else yaml_path.parent / doc["image"]
    try:
        with Image.open(image_path) as image:
            if image.mode in ("I", "I;16", "I;16B", "F"):
                raise ValueError(f"{image_path}: {image.mode} images are not supported (8-bit grey or colour only)")
            alpha = "A" in image.getbands() or "transparency" in image.info
            pixels = np.asarray(image.convert("RGBA" if alpha else "RGB"))
    except (UnidentifiedImageError, OSError) as error:
        raise ValueError(f"{image_path}: not a readable image ({error})") from None
    values = map_server_values(pixels, bool(negate), mode, occupied_thresh, free_thresh)
    free = values[::-1] == 0  # image row 0 is the top of the map; grid row 0 is at the origin (bottom)
    rows, cols = free.shape[0] // pixels_per_cell, free.shape[1] // pixels_per_cell
    if rows == 0 or cols == 0:
        raise ValueError(f"{image_path}: {free.shape[1]}x{free.shape[0]} pixels hold no whole {cell_size} m cell")
    k = pixels_per_cell
    cells_free = free[: rows * k, : cols * k].reshape(rows, k, cols, k).all(axis=(1, 3))
    return RosMap(grid=(~cells_free).astype(np.int64), cell_size=float(cell_size),
                  origin=(float(origin[0]), float(origin[1])), source=source)


def read_poses(path: str | Path, ros_map: RosMap) -> tuple[np.ndarray, np.ndarray]:
    """Starts and goals from a YAML list of ``{start: [x, y], goal: [x, y]}`` in metres (or ``{agents: [...]}``)."""
    import yaml

    source = str(path)
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except yaml.YAMLError as error:
        raise ValueError(f"{source}: not YAML ({str(error).splitlines()[0]})") from None
    agents = doc.get("agents") if isinstance(doc, dict) else doc
    if not isinstance(agents, list) or not agents:
        raise ValueError(f"{source}: expected a non-empty list of {{start: [x, y], goal: [x, y]}} (metres)")
    cells = []
    for i, entry in enumerate(agents):
        row = []
        for key in ("start", "goal"):
            point = entry.get(key) if isinstance(entry, dict) else None
            if (not isinstance(point, list) or len(point) != 2
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                               for v in point)):
                raise ValueError(f"{source}: agent {i}: {key} must be [x, y] in metres, got {point!r}")
            row.append(ros_map.cell_of(*point))
        cells.append(row)
    table = np.array(cells, dtype=np.int64)
    starts, goals = table[:, 0], table[:, 1]
    check_agents(ros_map.grid, starts, goals, source, lambda i: f"{source}: agent {i}",
                 lambda c: f"cell (row {int(c[0])}, column {int(c[1])}) at "
                           f"({ros_map.center_of(c)[0]:.3f}, {ros_map.center_of(c)[1]:.3f}) m")
    return starts, goals


def random_agents(grid: np.ndarray, num_agents: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Starts and goals drawn as the project's generator draws them (``instances.place_agents``)."""
    from dcc_core.data.instances import NoRoomError, place_agents

    if num_agents < 1:
        raise ValueError(f"--agents must be >= 1, got {num_agents}")
    try:
        return place_agents(np.random.default_rng(seed), grid, num_agents)
    except NoRoomError as error:
        raise ValueError(f"the map has no room for {num_agents} agents: {error}") from None


# --- converter ----------------------------------------------------------------------------------------
def scenarios_to_testset(map_path: Path, scen_paths: Sequence[Path], num_agents: int, out: Path) -> Path:
    from dcc_core.data import testsets

    return testsets.save(out, scenario_cases(map_path, scen_paths, num_agents))


def testset_to_scenarios(testset_path: Path, out_dir: Path, cases: int | None = None) -> list[Path]:
    """Each case as ``{stem}_{k}.map`` and ``{stem}_{k}.scen`` in ``out_dir`` (each case has its own map)."""
    from dcc_core.data import testsets

    loaded = testsets.load(testset_path)[:cases]
    stem = testset_path.name.removesuffix(".gz").removesuffix(".pth")
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for k, (grid, starts, goals) in enumerate(loaded):
        map_path = out_dir / f"{stem}_{k}.map"
        map_path.write_text(format_movingai_map(grid))
        scen_path = out_dir / f"{stem}_{k}.scen"
        scen_path.write_text(format_scenario(map_path.name, grid, starts, goals))
        written += [map_path, scen_path]
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dcc_core.data.maps", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    convert = commands.add_parser("convert", help="MovingAI map + scenarios -> test set, or test set -> "
                                  "MovingAI maps and scenarios")
    convert.add_argument("--map", type=Path, help="MovingAI .map (with --scen and --agents)")
    convert.add_argument("--scen", type=Path, nargs="+", help="MovingAI .scen files, one case each")
    convert.add_argument("--agents", type=int, help="the first N agents of every scenario")
    convert.add_argument("--test-set", type=Path, help="a test set (.pth, .pth.gz) to write as .map/.scen files")
    convert.add_argument("--cases", type=int, help="with --test-set: only the first N cases")
    convert.add_argument("--out", type=Path, required=True, help="test-set file, or a folder for .map/.scen")
    args = parser.parse_args(argv)
    to_testset = args.map is not None or args.scen is not None
    if to_testset == (args.test_set is not None):
        parser.exit(2, "python -m dcc_core.data.maps: error: give either --map, --scen and --agents, or --test-set\n")
    if to_testset and (args.map is None or not args.scen or args.agents is None):
        parser.exit(2, "python -m dcc_core.data.maps: error: --map, --scen and --agents go together\n")
    try:
        if to_testset:
            written = scenarios_to_testset(args.map, args.scen, args.agents, args.out)
            print(f"{written}: {len(args.scen)} cases of {args.agents} agents on {args.map.name}")
        else:
            if args.cases is not None and args.cases < 1:
                raise ValueError(f"--cases must be >= 1, got {args.cases}")
            files = testset_to_scenarios(args.test_set, args.out, args.cases)
            print(f"{args.out}: {len(files) // 2} maps and scenarios")
    except (OSError, ValueError) as error:
        message = f"{error.filename}: {error.strerror}" if isinstance(error, OSError) and error.strerror else error
        print(f"error: {message}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

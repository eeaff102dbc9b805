"""Maps and instances from outside: MovingAI .map/.scen, nav2 map_server maps, the converter, dcc-eval on them."""

from __future__ import annotations

import json
import pickle
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from dcc_core.data import maps, testsets
from dcc_core.data.trace import read_trace
from dcc_core.world.mapf import MAPFWorld, default_max_steps

from .conftest import BIN

DATA = Path(__file__).resolve().parent / "data" / "movingai"
ROOM_MAP = DATA / "room-12-8.map"
ROOM_SCENS = [DATA / "room-12-8-random-1.scen", DATA / "room-12-8-random-2.scen"]
# room-12-8.map as drawn (x the column, y the row from the top): '@', 'T', 'O', 'W' blocked.
ROOM = ["............",
        ".@@@..T.....",
        ".@....T..OO.",
        ".@....T..OO.",
        "......GG....",
        ".WWW....@@@.",
        ".....S......",
        "............"]


def dcc_eval(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "dcc-eval"), "--workers", "1", "--no-progress", *args],
                          capture_output=True, text=True, timeout=300)


# --- the step limit -----------------------------------------------------------------------------------
def test_step_limit_by_size_keeps_the_papers_and_grows_beyond_80x80() -> None:
    assert default_max_steps(40) == default_max_steps(40, 40) == 256
    assert default_max_steps(80) == default_max_steps(80, 80) == 386
    assert default_max_steps(32, 32) == default_max_steps(8, 12) == 256
    assert default_max_steps(64, 64) == 386
    assert default_max_steps(256, 257) == 1238  # den520d: 386 * 513 / 160, rounded up
    assert default_max_steps(160, 160) == 772
    world = MAPFWorld(np.zeros((8, 90), dtype=np.int64), np.array([[0, 0]]), np.array([[0, 89]]))
    assert world.max_steps == 386  # 8 + 90 = 98: over 80, under 160


def test_world_refuses_a_map_value_a_cast_would_hide() -> None:
    grid = np.zeros((4, 4))
    grid[1, 2] = 0.5
    with pytest.raises(ValueError, match=r"got 0.5 at \[1, 2\]"):
        MAPFWorld(grid, np.array([[0, 0]]), np.array([[3, 3]]))
    world = MAPFWorld(np.zeros((4, 4), dtype=np.float32), np.array([[0, 0]]), np.array([[3, 3]]))
    assert world.grid.dtype == np.int64


# --- MovingAI maps and scenarios ----------------------------------------------------------------------
def test_movingai_map_reads_as_drawn() -> None:
    grid = maps.read_movingai_map(ROOM_MAP)
    expected = np.array([[ch in "@OTW" for ch in row] for row in ROOM], dtype=np.int64)
    assert grid.shape == (8, 12)  # height x width: not square
    np.testing.assert_array_equal(grid, expected)
    assert maps.parse_movingai_map(maps.format_movingai_map(grid)).tolist() == grid.tolist()


def test_public_file_quirks_are_read_unchanged() -> None:
    # CRLF line ends, header keywords in either case and order, trailing blank lines.
    text = "type octile\r\nwidth 3\r\nHeight 2\r\nmap\r\n.T@\r\nGS.\r\n\r\n"
    np.testing.assert_array_equal(maps.parse_movingai_map(text), [[0, 1, 1], [0, 0, 0]])
    scen = maps.read_scenario(ROOM_SCENS[1])  # CRLF, octile optimal lengths with decimals
    assert len(scen) == 10 and scen.optimal[0] == pytest.approx(6.24264069)
    assert scen.starts[0].tolist() == [4, 6] and scen.goals[0].tolist() == [7, 1]  # (row, col) = (y, x)


@pytest.mark.parametrize(("text", "message"), [
    ("height 2\nwidth 2\nmap\n..\n..\n", "missing type"),
    ("type octile\nheight 2\nmap\n..\n..\n", "missing width"),
    ("type octile\nheight 2\nwidth 2\n..\n..\n", "malformed header line '..'"),
    ("type octile\nheight two\nwidth 2\nmap\n..\n..\n", "height 'two' and width '2' must be integers"),
    ("type octile\nheight 3\nwidth 2\nmap\n..\n..\n", "the header says height 3, the map has 2 rows"),
    ("type octile\nheight 2\nwidth 2\nmap\n..\n...\n", "map:6: map row 1 has 3 cells, the header says width 2"),
    ("type octile\nheight 2\nwidth 2\nmap\n..\n.x\n", "map:6: unknown terrain 'x' at x=1, y=1"),
])
def test_malformed_map_is_refused_in_one_line(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message) as error:
        maps.parse_movingai_map(text)
    assert "\n" not in str(error.value)


def _scen(rows: list[str], header: str = "version 1") -> str:
    return "\n".join([header, *rows]) + "\n"


ROW = "0\troom-12-8.map\t12\t8\t{}\t{}\t{}\t{}\t1"


@pytest.mark.parametrize(("rows", "message"), [
    ([ROW.format(0, 0, 11, 7), ROW.format(1, 1, 5, 0)], r"scen:3 \(agent 1\): start \(x=1, y=1\) is on a blocked cell"),
    ([ROW.format(0, 0, 6, 2)], r"scen:2 \(agent 0\): goal \(x=6, y=2\) is on a blocked cell"),
    ([ROW.format(0, 0, 12, 0)], r"goal \(x=12, y=0\) is off the 12x8 map"),
    ([ROW.format(0, -1, 1, 0)], r"start \(x=0, y=-1\) is off the 12x8 map"),
    ([ROW.format(0, 0, 5, 0), ROW.format(0, 0, 4, 0)], r"agents 0 and 1 share the start \(x=0, y=0\)"),
    ([ROW.format(0, 0, 5, 0), ROW.format(3, 0, 5, 0)], r"agents 0 and 1 share the goal \(x=5, y=0\)"),
    (["0\trandom-32-32-20.map\t32\t32\t0\t0\t5\t0\t5"], r"scen:2: written for a 32x32 map \(width x height\), "
                                                        r"the map is 12x8"),
    (["0\troom-12-8.map\t12\t8\t0\t0\t5"], "scen:2: expected 9 fields"),
    (["0\troom-12-8.map\t12\t8\ta\t0\t5\t0\t1"], "scen:2: bucket, width, height and the coordinates must be"),
])
def test_bad_scenarios_are_refused_in_one_line(rows: list[str], message: str) -> None:
    grid = maps.read_movingai_map(ROOM_MAP)
    with pytest.raises(ValueError, match=message) as error:
        maps.scenario_case(grid, maps.parse_scenario(_scen(rows)), len(rows))
    assert "\n" not in str(error.value)


@pytest.mark.parametrize(("text", "message"), [
    ("version 2\n" + ROW.format(0, 0, 5, 0) + "\n", r"scen:1: malformed header 'version 2'"),
    (ROW.format(0, 0, 5, 0) + "\n", "scen:1: malformed header"),
    ("", "malformed header 'an empty file'"),
    ("version 1\n", "no agents after the header"),
])
def test_malformed_scenario_header_is_refused(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        maps.parse_scenario(text)


def test_unreachable_goal_and_too_many_agents_are_refused() -> None:
    grid = np.zeros((3, 3), dtype=np.int64)
    grid[:, 1] = 1
    scen = maps.parse_scenario(_scen(["0\tw.map\t3\t3\t0\t0\t2\t0\t2"]))
    with pytest.raises(ValueError, match=r"goal \[0, 2\] of agent 0 is unreachable"):
        maps.scenario_case(grid, scen, 1)
    with pytest.raises(ValueError, match="holds 1 agents, asked for the first 2"):
        maps.scenario_case(grid, scen, 2)


def test_first_n_agents_of_a_scenario() -> None:
    grid = maps.read_movingai_map(ROOM_MAP)
    scen = maps.read_scenario(ROOM_SCENS[0])
    _, starts, goals = maps.scenario_case(grid, scen, 4)
    np.testing.assert_array_equal(starts, scen.starts[:4])
    np.testing.assert_array_equal(goals, scen.goals[:4])
    assert starts[0].tolist() == [3, 3] and goals[0].tolist() == [7, 4]  # the file's row 1: x=3 y=3 -> x=4 y=7


# --- the converter ------------------------------------------------------------------------------------
def test_converter_scenarios_to_test_set_and_back(tmp_path: Path) -> None:
    out = tmp_path / "room_6agents.pth"
    argv = ["convert", "--map", str(ROOM_MAP), "--scen", *map(str, ROOM_SCENS), "--agents", "6", "--out", str(out)]
    assert maps.main(argv) == 0
    loaded = testsets.load(out)
    grid = maps.read_movingai_map(ROOM_MAP)
    for case, scen_path in zip(loaded, ROOM_SCENS, strict=True):
        for got, want in zip(case, maps.scenario_case(grid, maps.read_scenario(scen_path), 6), strict=True):
            np.testing.assert_array_equal(got, want)
    assert maps.main(["convert", "--test-set", str(out), "--out", str(tmp_path / "back")]) == 0
    names = sorted(p.name for p in (tmp_path / "back").iterdir())
    assert names == ["room_6agents_0.map", "room_6agents_0.scen", "room_6agents_1.map", "room_6agents_1.scen"]
    again = [maps.scenario_case(maps.read_movingai_map(tmp_path / "back" / f"room_6agents_{k}.map"),
                                maps.read_scenario(tmp_path / "back" / f"room_6agents_{k}.scen"), 6) for k in (0, 1)]
    for a, b in zip(loaded, again, strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)
    # The written optimal lengths are the 4-connected shortest paths (the first agent of scenario 1: 5 steps).
    assert maps.read_scenario(tmp_path / "back" / "room_6agents_0.scen").optimal[0] == 5


def test_project_test_set_converts_to_movingai_files(tmp_path: Path) -> None:
    source = Path(__file__).resolve().parents[1] / "data/testsets/40length_8agents_0.3density.pth.gz"
    assert maps.main(["convert", "--test-set", str(source), "--cases", "2", "--out", str(tmp_path)]) == 0
    case = testsets.load(source)[1]
    got = maps.scenario_case(maps.read_movingai_map(tmp_path / "40length_8agents_0.3density_1.map"),
                             maps.read_scenario(tmp_path / "40length_8agents_0.3density_1.scen"), 8)
    for x, y in zip(case, got, strict=True):
        np.testing.assert_array_equal(x, y)


def test_converter_errors_are_one_line(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.scen"
    bad.write_text(_scen([ROW.format(1, 1, 5, 0)]))
    assert maps.main(["convert", "--map", str(ROOM_MAP), "--scen", str(bad), "--agents", "1",
                      "--out", str(tmp_path / "x.pth")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bad.scen:2 (agent 0): start (x=1, y=1) is on a blocked cell" in err
    assert not (tmp_path / "x.pth").exists()


# --- dcc-eval on the published layout and on MovingAI files ------------------------------------------
def test_dcc_eval_runs_the_published_layout_with_float32_maps(tmp_path: Path) -> None:
    source = Path(__file__).resolve().parents[1] / "data/testsets/40length_4agents_0.3density.pth.gz"
    cases = testsets.load(source)[:3]
    layout = [(cases[0][0], *cases[0][1:])] + [(g.astype(np.float32), s, t) for g, s, t in cases[1:]]
    published = tmp_path / "40length_4agents_0.3density.pth"
    published.write_bytes(pickle.dumps(layout, protocol=2))
    done = dcc_eval("--policy", "expert", "--test-set", str(published), "--json", str(tmp_path / "r.json"))
    assert done.returncode == 0, done.stderr
    record = json.loads((tmp_path / "r.json").read_text())
    assert record["cases"] == 3 and record["success_rate"] == 1.0 and record["max_steps"] == 256
    layout[2] = (np.where(cases[2][0] == 1, 1.0, 0.25).astype(np.float32), *cases[2][1:])
    published.write_bytes(pickle.dumps(layout, protocol=2))
    done = dcc_eval("--policy", "expert", "--test-set", str(published))
    assert done.returncode == 1
    assert done.stderr.count("\n") == 1
    assert "case 2: map values must be 0 (free) or 1 (obstacle), got 0.25" in done.stderr


def test_dcc_eval_on_a_movingai_map_and_scenarios(tmp_path: Path) -> None:
    done = dcc_eval("--policy", "expert", "--map", str(ROOM_MAP), "--scen", *map(str, ROOM_SCENS),
                    "--agents", "2", "5", "10", "--json", str(tmp_path / "r.json"))
    assert done.returncode == 0, done.stderr
    records = json.loads((tmp_path / "r.json").read_text())
    assert [r["num_agents"] for r in records] == [2, 5, 10]
    assert all(r["cases"] == 2 and r["success_rate"] == 1.0 and r["map_shape"] == [8, 12] for r in records)
    assert all(r["max_steps"] == 256 for r in records)
    assert "| room-12-8_10agents | 12x8 | 10 | 2 | 1.000 |" in done.stdout


def test_learned_policy_on_a_rectangular_map_is_the_same_batched_and_per_agent(lively_policy: Path,
                                                                               tmp_path: Path) -> None:
    # The network path (observations, FOV offsets, message rounds) on a map that is not square.
    traces = {}
    for form in ("batched", "per-agent"):
        traces[form] = tmp_path / f"{form}.jsonl"
        done = dcc_eval("--policy", str(lively_policy), "--form", form, "--map", str(ROOM_MAP), "--scen",
                        str(ROOM_SCENS[0]), "--agents", "10", "--max-steps", "20", "--trace", str(traces[form]))
        assert done.returncode == 0, done.stderr
    batched, per_agent = read_trace(traces["batched"]), read_trace(traces["per-agent"])
    assert len(batched) == 20 and batched == per_agent
    assert sum(len(r["requests"]) for r in batched) > 0, "the lively policy should communicate"


def test_dcc_eval_refuses_bad_scenario_and_mixed_inputs(tmp_path: Path) -> None:
    done = dcc_eval("--policy", "expert", "--map", str(ROOM_MAP), "--scen", str(ROOM_SCENS[0]), "--agents", "11")
    assert done.returncode == 1 and done.stderr.count("\n") == 1
    assert "holds 10 agents, asked for the first 11" in done.stderr
    done = dcc_eval("--policy", "expert", "--map", str(ROOM_MAP), "--agents", "4")
    assert done.returncode == 2 and "--map needs --scen and --agents" in done.stderr
    done = dcc_eval("--policy", "expert")
    assert done.returncode == 2 and "give --test-set" in done.stderr


# --- nav2 map_server maps -----------------------------------------------------------------------------
# A map drawn pixel by pixel, 23 x 15 at 0.05 m, as map_saver writes it: 254 free ('.'), 0 occupied ('#'),
# 205 unknown ('?'), and a light grey 230 (',') that is still free. At 0.1 m per cell (2 x 2 pixels) it is
# 11 x 7 cells; the top pixel row and the right pixel column hold no whole cell and are left out.
LAB_PIXELS = ["#######################",
              "......................#",  # cell row 6
              "......................#",
              "..####........?.......#",  # cell row 5: cells 1, 2 occupied, cell 7 one unknown pixel
              "..####................#",
              "..####................#",  # cell row 4
              "..####................#",
              "......................#",  # cell row 3: cell 6 one occupied pixel
              ".............#........#",
              "......................#",  # cell row 2
              "......................#",
              "........##......####..#",  # cell row 1: cells 4, 8, 9
              "........##......####..#",
              ",.....................#",  # cell row 0 (at the origin)
              "......................#"]
LAB_BLOCKED = {(1, 4), (1, 8), (1, 9), (3, 6), (4, 1), (4, 2), (5, 1), (5, 2), (5, 7)}
SHADES = {".": 254, "#": 0, "?": 205, ",": 230}
LAB_ORIGIN = [-1.0, 2.0, 0.0]


def draw_lab(folder: Path, file: str = "lab.pgm", rgba: np.ndarray | None = None, **overrides: object) -> Path:
    """LAB_PIXELS as a grey PGM (or ``rgba`` as a PNG) with its map_server YAML."""
    pixels = np.array([[SHADES[c] for c in row] for row in LAB_PIXELS], dtype=np.uint8)
    if rgba is None:
        Image.fromarray(pixels, mode="L").save(folder / file)
    else:
        Image.fromarray(rgba, mode="RGBA").save(folder / file)
    doc = {"image": file, "resolution": 0.05, "origin": LAB_ORIGIN, "negate": 0, "occupied_thresh": 0.65,
           "free_thresh": 0.196, "mode": "trinary", **overrides}
    path = folder / "lab.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def lab_grid() -> np.ndarray:
    grid = np.zeros((7, 11), dtype=np.int64)
    for cell in LAB_BLOCKED:
        grid[cell] = 1
    return grid


def test_nav2_map_cells_are_blocked_by_any_occupied_or_unknown_pixel(tmp_path: Path) -> None:
    ros_map = maps.read_ros_map(draw_lab(tmp_path), 0.1)
    np.testing.assert_array_equal(ros_map.grid, lab_grid())
    assert ros_map.origin == (-1.0, 2.0) and ros_map.cell_size == 0.1
    # The origin is kept: a pose maps to the cell whose square holds it, and a cell's centre back to that cell.
    assert ros_map.cell_of(-1.0 + 0.45, 2.0 + 0.15) == (1, 4)
    assert ros_map.center_of((1, 4)) == pytest.approx((-0.55, 2.15))
    for cell in [(0, 0), (6, 10), (3, 6)]:
        assert ros_map.cell_of(*ros_map.center_of(cell)) == cell
    coarse = maps.read_ros_map(draw_lab(tmp_path), 0.2)  # 4 x 4 pixels: 5 x 3 cells
    assert coarse.grid.shape == (3, 5) and coarse.grid[0, 2] == 1 and coarse.grid[0, 0] == 0


def test_nav2_png_negate_and_scale_mode(tmp_path: Path) -> None:
    negated = maps.read_ros_map(draw_lab(tmp_path, negate=1), 0.1)
    # Negated, dark is free: only the cells whose four pixels are all black stay free.
    assert sorted(map(tuple, np.argwhere(negated.grid == 0).tolist())) == [(1, 4), (1, 8), (1, 9), (4, 1), (4, 2),
                                                                          (5, 1), (5, 2)]
    pixels = np.array([[SHADES[c] for c in row] for row in LAB_PIXELS], dtype=np.uint8)
    rgba = np.dstack([pixels] * 3 + [np.full_like(pixels, 255)])
    rgba[14, 0, 3] = 0  # a transparent pixel in cell (0, 0): unknown in scale mode
    scaled = maps.read_ros_map(draw_lab(tmp_path, file="lab.png", rgba=rgba, mode="scale"), 0.1)
    expected = lab_grid()
    expected[0, 0] = 1  # the transparent pixel
    expected[5, 7] = 0  # the 205 pixel scales to occupancy 0 (free) where trinary calls it unknown
    np.testing.assert_array_equal(scaled.grid, expected)


def test_map_server_values_follow_nav2() -> None:
    shades = np.array([[0, 254, 205, 150, 100]], dtype=np.uint8)
    rgb = np.dstack([shades] * 3)
    # occ = 1 - shade / 255: 205 -> 0.196 (just above free_thresh), 150 -> 0.412, 100 -> 0.608.
    assert maps.map_server_values(rgb, False, "trinary", 0.65, 0.196).tolist() == [[100, 0, -1, -1, -1]]
    # scale: between the thresholds, rint((occ - free) / (occupied - free) * 100): 0.017 -> 0, 47.5 -> 48, 90.7 -> 91.
    assert maps.map_server_values(rgb, False, "scale", 0.65, 0.196).tolist() == [[100, 0, 0, 48, 91]]
    assert maps.map_server_values(rgb, False, "raw", 0.65, 0.196).tolist() == [[0, -1, -1, -1, 100]]


@pytest.mark.parametrize(("overrides", "cell", "message"), [
    ({}, 0.12, r"cell size 0.12 m is not a whole multiple of .*lab.yaml's resolution 0.05 m \(2.4 pixels\)"),
    ({}, 0.0, "cell size must be a positive number"),
    ({}, 1.0, "hold no whole 1.0 m cell"),
    ({"origin": [0.0, 0.0, 0.5]}, 0.1, "origin yaw must be 0"),
    ({"origin": [0.0, 0.0]}, 0.1, r"origin must be \[x, y, yaw\]"),
    ({"mode": "fancy"}, 0.1, "mode must be trinary, scale or raw"),
    ({"free_thresh": 0.9}, 0.1, "thresholds must satisfy"),
    ({"resolution": "fine"}, 0.1, "resolution must be a number, got 'fine'"),
    ({"image": "missing.pgm"}, 0.1, "missing.pgm: not a readable image"),
])
def test_bad_nav2_maps_are_refused_in_one_line(tmp_path: Path, overrides: dict, cell: float, message: str) -> None:
    path = draw_lab(tmp_path, **overrides)
    with pytest.raises(ValueError, match=message) as error:
        maps.read_ros_map(path, cell)
    assert "\n" not in str(error.value)


def test_nav2_map_without_a_threshold_is_refused(tmp_path: Path) -> None:
    path = draw_lab(tmp_path)
    doc = yaml.safe_load(path.read_text())
    del doc["occupied_thresh"]
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(ValueError, match="missing key 'occupied_thresh'"):
        maps.read_ros_map(path, 0.1)


def poses_file(folder: Path, agents: list[tuple[list[float], list[float]]]) -> Path:
    path = folder / "poses.yaml"
    path.write_text(yaml.safe_dump([{"start": s, "goal": g} for s, g in agents]))
    return path


def test_poses_in_metres_become_cells_through_the_origin(tmp_path: Path) -> None:
    ros_map = maps.read_ros_map(draw_lab(tmp_path), 0.1)
    starts, goals = maps.read_poses(poses_file(tmp_path, [([-0.95, 2.05], [-0.02, 2.68]),
                                                          ([-0.51, 2.39], [-0.77, 2.01])]), ros_map)
    assert starts.tolist() == [[0, 0], [3, 4]] and goals.tolist() == [[6, 9], [0, 2]]


@pytest.mark.parametrize(("agents", "message"), [
    ([([-0.95, 2.05], [-0.55, 2.15])], r"agent 0: goal cell \(row 1, column 4\) at \(-0.550, 2.150\) m is on a "),
    ([([-1.05, 2.05], [-0.02, 2.68])], r"agent 0: start cell \(row 0, column -1\) .* is off the 11x7 map"),
    ([([-0.95, 2.05], [-0.02, 2.68]), ([-0.91, 2.09], [-0.2, 2.6])], "agents 0 and 1 share the start cell"),
    ([([-0.95, 2.05], "here")], r"agent 0: goal must be \[x, y\] in metres, got 'here'"),
])
def test_bad_poses_are_refused_in_one_line(tmp_path: Path, agents: list, message: str) -> None:
    ros_map = maps.read_ros_map(draw_lab(tmp_path), 0.1)
    with pytest.raises(ValueError, match=message):
        maps.read_poses(poses_file(tmp_path, agents), ros_map)


def test_random_agents_on_a_nav2_map_are_seeded_and_valid(tmp_path: Path) -> None:
    grid = maps.read_ros_map(draw_lab(tmp_path), 0.1).grid
    a = maps.random_agents(grid, 6, seed=4)
    b = maps.random_agents(grid, 6, seed=4)
    np.testing.assert_array_equal(a[0], b[0])
    MAPFWorld(grid, *a)  # a valid instance
    assert not grid[a[0][:, 0], a[0][:, 1]].any()
    with pytest.raises(ValueError, match="no room for 60 agents"):
        maps.random_agents(grid, 60, seed=4)

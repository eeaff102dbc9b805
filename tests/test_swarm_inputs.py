"""Instances from outside in the swarm: the published layout with float32 maps, MovingAI maps and scenarios, and a
nav2 map_server map through the robot pose path. Real rclpy nodes in separate OS processes over Fast DDS."""

from __future__ import annotations

import json
import math
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dcc_core.data import testsets
from dcc_core.data.trace import read_trace

from .conftest import BIN, MAX_STEPS, run_eval_trace, run_swarm
from .test_maps import LAB_ORIGIN, ROOM_MAP, ROOM_SCENS, draw_lab, lab_grid, poses_file

pytestmark = pytest.mark.ros
PROCS = Path(__file__).resolve().parent / "ros_procs"


def swarm(policy: Path, out: Path, env: dict[str, str], *extra: str) -> subprocess.CompletedProcess:
    cmd = [str(BIN / "dcc-swarm"), "--policy", str(policy), "--out", str(out), "--quiet", *extra]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=400)


def test_swarm_runs_the_published_layout_with_float32_maps(lively_policy: Path, ros_env: dict[str, str],
                                                            tmp_path: Path) -> None:
    cases = testsets.generate(12, 4, 0.2, 2, seed=21)
    published = tmp_path / "12length_4agents_0.2density.pth"
    # As the authors' files are: case 0's map int64, the others float32.
    published.write_bytes(pickle.dumps([cases[0], (cases[1][0].astype(np.float32), *cases[1][1:])], protocol=2))
    done = run_swarm(lively_policy, published, tmp_path / "swarm", ros_env, "--case", "1")
    assert done.returncode == 0, done.stdout + done.stderr
    # The reference: the same case as int64 in a file of its own, rolled out in process.
    reference = testsets.save(tmp_path / "12length_4agents_0.2density_case1.pth", [cases[1]])
    run_eval_trace(lively_policy, reference, tmp_path / "eval.jsonl")
    got, want = read_trace(tmp_path / "swarm" / "trace.jsonl"), read_trace(tmp_path / "eval.jsonl")
    assert {r.pop("case") for r in got} == {1} and {r.pop("case") for r in want} == {0}  # its own file: case 0
    assert len(got) == MAX_STEPS and got == want


def test_swarm_runs_a_movingai_scenario_for_increasing_agent_counts(lively_policy: Path, ros_env: dict[str, str],
                                                                     tmp_path: Path) -> None:
    done = swarm(lively_policy, tmp_path / "swarm", ros_env, "--map", str(ROOM_MAP), "--scen", str(ROOM_SCENS[0]),
                 "--agents", "3", "6", "--max-steps", "16")
    assert done.returncode == 0, done.stdout + done.stderr
    for n in (3, 6):
        trace = tmp_path / f"eval{n}.jsonl"
        evaluated = subprocess.run([str(BIN / "dcc-eval"), "--policy", str(lively_policy), "--map", str(ROOM_MAP),
                                    "--scen", str(ROOM_SCENS[0]), "--agents", str(n), "--form", "per-agent",
                                    "--max-steps", "16", "--workers", "1", "--no-progress", "--trace", str(trace)],
                                   capture_output=True, text=True, timeout=300)
        assert evaluated.returncode == 0, evaluated.stderr
        got = read_trace(tmp_path / "swarm" / f"{n}agents" / "trace.jsonl")
        assert len(got[0]["positions"]) == n and got == read_trace(trace)
        summary = json.loads((tmp_path / "swarm" / f"{n}agents" / "summary.json").read_text())
        assert summary["timeouts"] == 0


def test_swarm_refuses_bad_map_inputs_in_one_line(lively_policy: Path, ros_env: dict[str, str],
                                                  tmp_path: Path) -> None:
    bad = tmp_path / "other.scen"
    bad.write_text("version 1\n0\tbig.map\t32\t32\t0\t0\t5\t0\t5\n")
    cases = [(["--map", str(ROOM_MAP), "--scen", str(bad), "--agents", "1"], "written for a 32x32 map"),
             (["--map", str(draw_lab(tmp_path)), "--cell-size", "0.12"], "not a whole multiple"),
             (["--map", str(draw_lab(tmp_path)), "--agents", "2"], "a nav2 map needs --cell-size"),
             (["--scen", str(ROOM_SCENS[0])], "--scen, --cell-size and --poses go with --map")]
    for extra, message in cases:
        done = swarm(lively_policy, tmp_path / "out", ros_env, *extra)
        assert done.returncode == 2 and message in done.stderr, done.stderr
        assert done.stderr.count("\n") == 1


def test_nav2_map_through_the_robot_pose_path(lively_policy: Path, ros_env: dict[str, str], tmp_path: Path) -> None:
    """The map's origin is kept: poses in metres land in the cells /dcc/map says, and noisy robots driving to
    their goal poses give the episode the grid path gives."""
    yaml_path = draw_lab(tmp_path)
    agents = [([-0.95, 2.05], [-0.02, 2.68]), ([-0.51, 2.39], [-0.77, 2.01]), ([-0.12, 2.03], [-0.93, 2.55]),
              ([-0.33, 2.61], [-0.42, 2.12])]
    poses = poses_file(tmp_path, agents)
    listener = subprocess.Popen([sys.executable, str(PROCS / "map_listener.py"), str(tmp_path / "heard.json")],
                                env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    common = ["--map", str(yaml_path), "--cell-size", "0.1", "--poses", str(poses), "--max-steps", "10"]
    try:
        robots = swarm(lively_policy, tmp_path / "robots", ros_env, *common, "--pose-source", "robots",
                       "--fake-robots")
        assert robots.returncode == 0, robots.stdout + robots.stderr
        assert listener.wait(timeout=60) == 0, listener.stdout.read()
    finally:
        if listener.poll() is None:
            listener.kill()
    grid = swarm(lively_policy, tmp_path / "grid", ros_env, *common)
    assert grid.returncode == 0, grid.stdout + grid.stderr
    trace = read_trace(tmp_path / "robots" / "trace.jsonl")
    assert len(trace) == 10 and trace == read_trace(tmp_path / "grid" / "trace.jsonl")

    heard = json.loads((tmp_path / "heard.json").read_text())
    grid_msg = heard["map"]
    assert (grid_msg["width"], grid_msg["height"]) == (11, 7) and grid_msg["frame_id"] == "map"
    assert grid_msg["resolution"] == pytest.approx(0.1) and grid_msg["origin"] == pytest.approx(LAB_ORIGIN[:2])
    blocked = np.array(grid_msg["data"]).reshape(7, 11) == 100  # row-major from the origin, as nav_msgs says
    np.testing.assert_array_equal(blocked, lab_grid() == 1)
    res, (ox, oy) = grid_msg["resolution"], grid_msg["origin"]

    def cell(x: float, y: float) -> list[int]:  # the OccupancyGrid's own convention
        return [math.floor((y - oy) / res), math.floor((x - ox) / res)]

    assert trace[0]["positions"] == [cell(*start) for start, _ in agents]
    for (start, goal), at, to in zip(agents, heard["poses"]["xy"], heard["goals"]["xy"], strict=True):
        assert cell(*at) == cell(*start) and cell(*to) == cell(*goal)  # published as those cells' centres
        assert not blocked[tuple(cell(*at))] and not blocked[tuple(cell(*to))]

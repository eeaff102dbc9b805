"""The trace renderer: a GIF frame per step plus the final configuration, the request and reply edges drawn
where the trace says, side-by-side panels, clear errors on bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from matplotlib.colors import to_rgb
from PIL import Image

from dcc_core.data.instances import random_instance
from dcc_core.data.trace import TraceWriter, read_trace, trace_record
from dcc_core.render import REPLY_COLOR, REQUEST_COLOR, Renderer, make_panel
from dcc_core.render import main as render_main
from dcc_core.world.mapf import MAPFWorld


def _write_instance(path: Path, grid: np.ndarray, starts: np.ndarray, goals: np.ndarray) -> Path:
    np.savez(path, grid=grid, starts=starts, goals=goals)
    return path


def test_renders_one_frame_per_step_and_the_final_configuration(tmp_path: Path) -> None:
    grid, starts, goals = random_instance(np.random.default_rng(1), 10, 3, 0.2)
    world = MAPFWorld(grid, starts, goals, max_steps=4)
    trace = TraceWriter(tmp_path / "t.jsonl")
    rng = np.random.default_rng(0)
    while world.t < world.max_steps and not world.done:
        before = world.positions.copy()
        actions = rng.integers(0, 5, 3)
        result = world.step(actions)
        trace.write(0, world.t - 1, before, actions, result.rewards, [(0, 1)] if world.t % 2 else [])
    trace.close()
    _write_instance(tmp_path / "i.npz", grid, starts, goals)
    assert render_main([str(tmp_path / "t.jsonl"), "--instance", str(tmp_path / "i.npz"), "--fps", "2",
                        "--out", str(tmp_path / "e.gif")]) == 0
    gif = Image.open(tmp_path / "e.gif")
    # One frame per step, one for where the agents stand after the last, then that one held for 2 s.
    durations = []
    for k in range(gif.n_frames):
        gif.seek(k)
        durations.append(gif.info["duration"])
    assert sum(durations) == (world.t + 1 + 2 * 2) * 500
    panel = make_panel(read_trace(tmp_path / "t.jsonl"), grid)
    assert np.array_equal(panel.final, world.positions)  # the world's rules applied to the last step


def _two_agents() -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Two agents four cells apart on an empty 12x12 map; agent 0 asks agent 1 at step 0, nobody at step 1."""
    grid = np.zeros((12, 12), dtype=np.int64)
    goals = np.array([[10, 10], [1, 1]])
    pos = np.array([[6, 2], [6, 6]])
    stay = np.array([4, 4])
    trace = [trace_record(0, 0, pos, stay, np.zeros(2), [(0, 1)]), trace_record(0, 1, pos, stay, np.zeros(2), [])]
    return grid, goals, trace


def _count(pixels: np.ndarray, color: str, tol: int = 40) -> np.ndarray:
    rgb = np.array(to_rgb(color)) * 255
    return np.abs(pixels.astype(int) - rgb).max(axis=2) <= tol


def test_request_and_reply_edges_are_drawn_between_the_two_agents() -> None:
    grid, goals, trace = _two_agents()
    renderer = Renderer([make_panel(trace, grid)], grid, goals)
    try:
        with_request, without = renderer.pixels(0), renderer.pixels(1)
        r0, c0 = renderer.to_pixel(0, (6, 2))
        r1, c1 = renderer.to_pixel(0, (6, 6))
    finally:
        renderer.close()
    for color in (REQUEST_COLOR, REPLY_COLOR):
        assert not _count(without, color)[r0 - 40:r0 + 40, c0:c1].any(), f"{color} drawn with no request"
        mask = _count(with_request, color)
        rows, cols = np.nonzero(mask)
        assert len(rows) > 20, f"no {color} edge drawn"
        # The edge lies between the two agents (the legend's swatch, below the map, is outside this box).
        inside = (cols >= c0) & (cols <= c1) & (np.abs(rows - r0) <= (c1 - c0) // 2)
        assert inside.sum() > 20, f"the {color} edge is not between the agents"
    # Both arcs bow to the same side of their own direction, so a request and its reply lie on opposite
    # sides of the line between the two agents.
    req_rows = np.nonzero(_count(with_request, REQUEST_COLOR)[:, c0 + 5:c1 - 5])[0]
    rep_rows = np.nonzero(_count(with_request, REPLY_COLOR)[:, c0 + 5:c1 - 5])[0]
    req_rows, rep_rows = req_rows[np.abs(req_rows - r0) < 60], rep_rows[np.abs(rep_rows - r0) < 60]
    assert (req_rows.mean() - r0) * (rep_rows.mean() - r0) < 0


def test_side_by_side_panels_and_one_frame_as_png(tmp_path: Path) -> None:
    grid, goals, trace = _two_agents()
    for name, records in (("a.jsonl", trace), ("b.jsonl", trace[1:])):
        (tmp_path / name).write_text("".join(json.dumps(r) + "\n" for r in records))
    _write_instance(tmp_path / "i.npz", grid, np.array([[6, 2], [6, 6]]), goals)
    assert render_main([str(tmp_path / "a.jsonl"), "--compare", str(tmp_path / "b.jsonl"), "--labels", "A", "B",
                        "--instance", str(tmp_path / "i.npz"), "--frame", "0", "--out", str(tmp_path / "f.png")]) == 0
    png = np.asarray(Image.open(tmp_path / "f.png").convert("RGB"))
    left, right = png[:, : png.shape[1] // 2], png[:, png.shape[1] // 2:]
    assert _count(left, REQUEST_COLOR).sum() > 20, "panel A shows its step-0 request"
    assert _count(right[: int(png.shape[0] * 0.9)], REQUEST_COLOR).sum() == 0, "panel B's step 0 has none"


def test_bad_input_is_a_one_line_error(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    (tmp_path / "t.jsonl").write_text("")
    assert render_main([str(tmp_path / "t.jsonl"), "--instance", str(tmp_path / "nope.npz"),
                        "--out", str(tmp_path / "e.gif")]) == 2
    assert capsys.readouterr().err.startswith("render: ")
    grid, goals, trace = _two_agents()
    _write_instance(tmp_path / "i.npz", grid, np.array([[6, 2], [6, 6]]), goals)
    two_cases = trace + [dict(trace[0], case=1)]
    (tmp_path / "t.jsonl").write_text("".join(json.dumps(r) + "\n" for r in two_cases))
    for extra, message in ((["--labels", "A", "B"], "2 labels for 1 traces"),
                           ([], "choose one with --case"), (["--case", "7"], "no step for case 7")):
        assert render_main([str(tmp_path / "t.jsonl"), "--instance", str(tmp_path / "i.npz"), *extra,
                            "--out", str(tmp_path / "e.gif")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("render: ") and message in err and err.count("\n") == 1, err
    assert not (tmp_path / "e.gif").exists()

"""The trace renderer: one GIF frame per step, clear errors on bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from dcc_core.instances import random_instance
from dcc_core.render import main as render_main
from dcc_core.trace import TraceWriter
from dcc_core.world import MAPFWorld


def test_renders_one_frame_per_step(tmp_path: Path) -> None:
    grid, starts, goals = random_instance(np.random.default_rng(1), 10, 3, 0.2)
    world = MAPFWorld(grid, starts, goals, max_steps=7)
    trace = TraceWriter(tmp_path / "t.jsonl")
    rng = np.random.default_rng(0)
    while world.t < world.max_steps and not world.done:
        before = world.positions.copy()
        actions = rng.integers(0, 5, 3)
        result = world.step(actions)
        trace.write(0, world.t - 1, before, actions, result.rewards, [(0, 1)] if world.t % 2 else [])
    trace.close()
    np.savez(tmp_path / "i.npz", grid=grid, starts=starts, goals=goals)
    assert render_main([str(tmp_path / "t.jsonl"), "--instance", str(tmp_path / "i.npz"),
                        "--out", str(tmp_path / "e.gif")]) == 0
    assert Image.open(tmp_path / "e.gif").n_frames == world.t


def test_missing_instance_is_a_one_line_error(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    (tmp_path / "t.jsonl").write_text("")
    assert render_main([str(tmp_path / "t.jsonl"), "--instance", str(tmp_path / "nope.npz"),
                        "--out", str(tmp_path / "e.gif")]) == 2
    assert capsys.readouterr().err.startswith("render: ")

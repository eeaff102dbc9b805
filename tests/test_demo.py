"""`make demo`'s script end to end on a small swarm: the episode over ROS 2, RR-N2 in process, the GIF and
the closing summary, whose counts must be the swarm's own and an independent RR-N2 evaluation's."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dcc_core.data.trace import read_trace
from tests.conftest import BIN, ROOT, make_test_set

MAX_STEPS = 10


def _row(stdout: str, label: str) -> list[int]:
    """The numbers of a summary row: [steps, requests, messages] (kB left out), or [requests] alone."""
    line = next(line for line in stdout.splitlines() if line.startswith(label))
    numbers = [v for v in line[len(label):].split() if re.fullmatch(r"[\d.]+", v)]
    return [int(v) for v in numbers[:3]]


@pytest.mark.ros
def test_demo_script_runs_a_swarm_and_summarises_it_beside_rr_n2(tmp_path: Path, ros_env: dict[str, str],
                                                                  lively_policy: Path) -> None:
    test_set = make_test_set(tmp_path, 10, 4, seed=4)  # the lively agents ask 7 times in 10 steps
    out = tmp_path / "demo"
    env = {**ros_env, "DEMO_POLICY": str(lively_policy), "DEMO_TESTSET": str(test_set), "DEMO_CASE": "0",
           "DEMO_OUT": str(out), "DEMO_MAX_STEPS": str(MAX_STEPS)}
    done = subprocess.run(["bash", str(ROOT / "scripts" / "demo.sh")], env=env, capture_output=True, text=True,
                          timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((out / "swarm" / "summary.json").read_text())
    assert summary["steps"] == MAX_STEPS and summary["requests"] > 0  # lively agents ask each other

    dcc = _row(done.stdout, "DCC, this ROS 2 swarm (measured)")
    assert dcc == [summary["steps"], summary["requests"], summary["messages"]]

    # RR-N2's row is what dcc-eval measures for the same policy and case in rr-n2 mode.
    report = tmp_path / "rr.json"
    subprocess.run([str(BIN / "dcc-eval"), "--policy", str(lively_policy), "--test-set", str(test_set),
                    "--comm-mode", "rr-n2", "--max-steps", str(MAX_STEPS), "--workers", "1", "--no-progress",
                    "--json", str(report)], check=True, capture_output=True, timeout=300)
    rr = json.loads(report.read_text())["per_case"][0]
    rr_row = _row(done.stdout, "RR-N2, on its own episode (in process)")
    assert rr_row[:2] == [rr["steps"], rr["requests"]]
    assert sum(len(r["requests"]) for r in read_trace(out / "rr-n2_trace.jsonl")) == rr["requests"]

    # What RR-N2 would have asked on the swarm's own moves: each agent its nearest two in view (9x9).
    would = 0
    for rec in read_trace(out / "swarm" / "trace.jsonl"):
        pos = np.asarray(rec["positions"])
        in_view = (np.abs(pos[:, None] - pos[None]).max(axis=2) <= 4).sum(axis=1) - 1
        would += int(np.minimum(in_view, 2).sum())
    assert _row(done.stdout, "RR-N2, had it asked on the DCC episode") == [would]

    gif = Image.open(out / "episode.gif")
    assert gif.size[0] > gif.size[1] and gif.n_frames >= 2  # two panels side by side, animated
    assert Image.open(out / "frame.png").size == gif.size
    assert re.search(r"a request and its reply \d+ B", done.stdout)


def test_progress_is_one_live_line_or_a_line_per_step(capsys) -> None:  # noqa: ANN001
    from dcc_ros.progress import EpisodeProgress

    steps = [(0, 0, 0), (1, 1, 2), (1, 1, 2), (2, 3, 5)]  # (step, on goal, requests so far); one repeated
    for mode in ("bar", "lines"):
        progress = EpisodeProgress(mode)
        progress.tick()
        for step, on_goal, so_far in steps:
            progress.step(7, step, 256, on_goal, 4, so_far - (so_far and 1), so_far, [3] if step == 2 else [])
        progress.close()
        out = capsys.readouterr().out
        if mode == "lines":
            assert out.splitlines() == ["step    0 | on goal   0/4 | requests    0",
                                        "step    1 | on goal   1/4 | requests    1",
                                        "step    2 | on goal   3/4 | requests    4 | lost [3]"]
        else:
            # Redrawn in place (carriage returns), never a new line per step; the last state is on it.
            assert out.count("\n") <= 2 and "\r" in out
            assert "step 3/256 | on goal 3/4 | requests 5 | lost [3]" in out.split("\r")[-1]

"""Render a trace (dcc-eval --trace or dcc-swarm's trace.jsonl) as an animated GIF.

    python -m dcc_core.render OUT/trace.jsonl --instance OUT/instance.npz --out OUT/episode.gif

Obstacles dark, goals as hollow squares, agents as coloured discs, and each step's request/reply edges
as lines from requester to receiver.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402

from dcc_core.trace import read_trace  # noqa: E402


def render(trace: list[dict], grid: np.ndarray, goals: np.ndarray, out: Path, case: int | None = None,
           fps: int = 4) -> int:
    """Write the GIF; returns the number of frames."""
    steps = [r for r in trace if case is None or r["case"] == case]
    if not steps:
        raise ValueError("the trace holds no step for this case")
    n = len(goals)
    colors = plt.get_cmap("tab20")(np.arange(n) % 20)
    fig, ax = plt.subplots(figsize=(6, 6), dpi=80)
    ax.imshow(grid, cmap="Greys", vmin=0, vmax=1.6, origin="upper")
    ax.scatter(goals[:, 1], goals[:, 0], marker="s", s=60, facecolors="none", edgecolors=colors, linewidths=1.5)
    ax.set_xticks([])
    ax.set_yticks([])
    start = np.asarray(steps[0]["positions"])
    discs = ax.scatter(start[:, 1], start[:, 0], s=70, c=colors, edgecolors="black", linewidths=0.5, zorder=3)
    edges: list = []
    title = ax.set_title("")

    def frame(k: int) -> None:
        rec = steps[k]
        pos = np.asarray(rec["positions"])
        discs.set_offsets(pos[:, ::-1])
        for line in edges:
            line.remove()
        edges.clear()
        for i, j in rec["requests"]:
            edges.append(ax.plot([pos[i, 1], pos[j, 1]], [pos[i, 0], pos[j, 0]], color="tab:red", lw=1.2,
                                 alpha=0.8)[0])
        title.set_text(f"step {rec['step']}  |  on goal {int((pos == goals).all(axis=1).sum())}/{n}  |  "
                       f"requests {len(rec['requests'])}")

    anim = FuncAnimation(fig, frame, frames=len(steps), interval=1000 // fps)
    anim.save(str(out), writer=PillowWriter(fps=fps))
    plt.close(fig)
    return len(steps)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dcc_core.render", description="trace -> animated GIF")
    ap.add_argument("trace")
    ap.add_argument("--instance", required=True, help=".npz with grid, starts, goals (dcc-swarm writes one)")
    ap.add_argument("--case", type=int, default=None)
    ap.add_argument("--fps", type=int, default=4)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    try:
        data = np.load(args.instance)
        frames = render(read_trace(args.trace), data["grid"], data["goals"], Path(args.out), args.case, args.fps)
    except (OSError, KeyError, ValueError) as err:
        print(f"render: {err}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} ({frames} frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

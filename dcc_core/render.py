"""Render traces (dcc-eval --trace or dcc-swarm's trace.jsonl) as an animated GIF, or one frame as a PNG.

    python -m dcc_core.render OUT/trace.jsonl --instance OUT/instance.npz --out OUT/episode.gif
    python -m dcc_core.render A.jsonl --compare B.jsonl --labels DCC RR-N2 --instance I.npz --out AB.gif
    python -m dcc_core.render OUT/trace.jsonl --instance OUT/instance.npz --frame 30 --out frame.png

Obstacles dark, goals as hollow squares, agents as numbered discs. Each step's communication is drawn
where it happens: for every (requester, receiver) pair of the step, a red arrow from the requester to
the agent it asks and a blue arrow back, the reply. With ``--compare`` the traces play side by side on
the same instance (the same case of each), one panel each; a panel whose episode ended first shows its
final configuration.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from dcc_core.data.trace import read_trace  # noqa: E402
from dcc_core.world.mapf import resolve_moves  # noqa: E402

# Saturated edge colours, far from every agent colour (a pastel palette), so an edge is never mistaken
# for an agent and a test can find an edge by its colour.
REQUEST_COLOR = "#e41a1c"
REPLY_COLOR = "#377eb8"
AGENT_CMAP = "Set3"
# Every arc bows to the same side of its own direction, a request more than a reply: a request and its reply
# lie on either side of the line between the two agents, and where both agents ask each other (RR-N2 often does)
# the four arcs still differ.
REQUEST_BEND = 0.6
REPLY_BEND = 0.3
HEAD = 0.45  # arrow head length, cells


def _arc(a: np.ndarray, b: np.ndarray, bend: float, samples: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """A quadratic arc from a to b bowing ``bend`` of its length to one side, trimmed at both ends so it
    stops short of the discs, and the triangle of its arrow head at b."""
    d = b - a
    control = (a + b) / 2 + bend / 2 * np.array([d[1], -d[0]])
    length = float(np.hypot(*d)) or 1.0
    trim = min(0.3, 0.3 * length) / length  # about a disc's radius at each end, as a share of the chord
    t = np.linspace(trim, 1 - trim, samples)[:, None]
    curve = (1 - t) ** 2 * a + 2 * (1 - t) * t * control + t**2 * b
    tip, back = curve[-1], curve[-1] - curve[-2]
    back = back / (float(np.hypot(*back)) or 1.0)
    side = np.array([-back[1], back[0]])
    head = np.array([tip, tip - HEAD * back + HEAD / 2 * side, tip - HEAD * back - HEAD / 2 * side])
    return curve[:-1] if len(curve) > 2 else curve, head


@dataclass
class Panel:
    """One episode: its trace records (positions before each step) and the positions after the last."""

    label: str
    records: list[dict]
    final: np.ndarray

    @property
    def steps(self) -> int:
        return len(self.records)

    def state(self, k: int) -> tuple[np.ndarray, list[list[int]], int, int]:
        """(positions, request pairs, step, requests up to and with this step) of frame k."""
        if k < len(self.records):
            rec = self.records[k]
            return np.asarray(rec["positions"]), rec["requests"], rec["step"], self._cumulative[k]
        return self.final, [], self.steps, self._cumulative[-1] if self.records else 0

    def __post_init__(self) -> None:
        self._cumulative = np.cumsum([len(r["requests"]) for r in self.records]).tolist()


def make_panel(trace: list[dict], grid: np.ndarray, case: int | None = None, label: str = "") -> Panel:
    """The records of one case (the only one, or ``case``) and where its agents stood after the last step."""
    cases = sorted({r["case"] for r in trace})
    if case is None and len(cases) > 1:
        raise ValueError(f"the trace holds cases {cases}: choose one with --case")
    records = [r for r in trace if case is None or r["case"] == case]
    if not records:
        raise ValueError(f"the trace holds no step for case {case}" if case is not None else "the trace is empty")
    last = records[-1]
    final, _ = resolve_moves(grid, np.asarray(last["positions"]), np.asarray(last["actions"]))
    return Panel(label, records, final)


class Renderer:
    """A figure with one axis per panel; ``draw(k)`` shows frame k of every panel."""

    def __init__(self, panels: Sequence[Panel], grid: np.ndarray, goals: np.ndarray, dpi: int = 90) -> None:
        if not panels:
            raise ValueError("nothing to render")
        n = len(goals)
        for p in panels:
            if np.asarray(p.records[0]["positions"]).shape != (n, 2):
                raise ValueError(f"the trace has {len(p.records[0]['positions'])} agents, the instance {n}")
        self.panels, self.grid, self.goals = list(panels), grid, goals
        self.frames = max(p.steps for p in panels) + 1  # + the final configuration
        colors = plt.get_cmap(AGENT_CMAP)(np.arange(n) % 12)
        self.fig, axes = plt.subplots(1, len(panels), figsize=(6.0 * len(panels), 6.4), dpi=dpi, squeeze=False)
        self.axes = list(axes[0])
        self.discs, self.edge_artists, self.titles = [], [], []
        for ax, panel in zip(self.axes, self.panels, strict=True):
            ax.imshow(grid, cmap="Greys", vmin=0, vmax=1.6, origin="upper", interpolation="nearest")
            ax.scatter(goals[:, 1], goals[:, 0], marker="s", s=70, c=colors, edgecolors="dimgray", linewidths=0.8)
            ax.set_xticks([])
            ax.set_yticks([])
            pos = panel.state(0)[0]
            self.discs.append(ax.scatter(pos[:, 1], pos[:, 0], s=45, c=colors, edgecolors="black", linewidths=0.6,
                                         zorder=3))
            # One collection per colour and kind, refilled every frame: a patch per arrow redraws too slowly.
            artists = []
            for color in (REQUEST_COLOR, REPLY_COLOR):
                artists.append(ax.add_collection(LineCollection([], colors=color, linewidths=1.4, zorder=5)))
                artists.append(ax.add_collection(PolyCollection([], facecolors=color, edgecolors="none", zorder=5)))
            self.edge_artists.append(artists)
            self.titles.append(ax.set_title(panel.label, fontsize=10, loc="left"))
        handles = [Line2D([], [], color=REQUEST_COLOR, lw=1.8, label="request: asker -> asked"),
                   Line2D([], [], color=REPLY_COLOR, lw=1.8, label="reply")]
        self.fig.legend(handles=handles, loc="lower center", ncol=2, frameon=False, fontsize=9)
        self.fig.subplots_adjust(left=0.02, right=0.98, top=0.9, bottom=0.07, wspace=0.05)

    def draw(self, k: int) -> None:
        n = len(self.goals)
        for panel, discs, artists, title in zip(self.panels, self.discs, self.edge_artists, self.titles, strict=True):
            pos, pairs, step, so_far = panel.state(min(k, panel.steps))
            discs.set_offsets(pos[:, ::-1])
            req_lines, req_heads, rep_lines, rep_heads = self._edges(pos, pairs)
            for artist, segments in zip(artists, (req_lines, req_heads, rep_lines, rep_heads), strict=True):
                artist.set_segments(segments) if isinstance(artist, LineCollection) else artist.set_verts(segments)
            on_goal = int((pos == self.goals).all(axis=1).sum())
            if k < panel.steps:
                status = f"step {step}  |  on goal {on_goal}/{n}  |  requests {len(pairs)} ({so_far} so far)"
            else:
                status = f"after {step} steps: {on_goal}/{n} on goal  |  {so_far} requests"
            title.set_text(f"{panel.label}\n{status}" if panel.label else status)

    def _edges(self, pos: np.ndarray, pairs: list[list[int]]) -> tuple[list, list, list, list]:
        """Curves and arrow heads (in data coordinates: x column, y row) of every request i -> j and its
        reply j -> i."""
        req_lines, req_heads, rep_lines, rep_heads = [], [], [], []
        for i, j in pairs:
            for a, b, bend, lines, heads in ((pos[i], pos[j], REQUEST_BEND, req_lines, req_heads),
                                             (pos[j], pos[i], REPLY_BEND, rep_lines, rep_heads)):
                line, head = _arc(np.array([a[1], a[0]], float), np.array([b[1], b[0]], float), bend)
                lines.append(line)
                heads.append(head)
        return req_lines, req_heads, rep_lines, rep_heads

    def pixels(self, k: int) -> np.ndarray:
        """Frame k as an (H, W, 3) uint8 array."""
        self.draw(k)
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()

    def to_pixel(self, panel: int, cell: Sequence[float]) -> tuple[int, int]:
        """(row, column) in ``pixels()`` of a (row, column) cell centre in panel ``panel``."""
        x, y = self.axes[panel].transData.transform((cell[1], cell[0]))
        return int(round(self.fig.canvas.get_width_height()[1] - y)), int(round(x))

    def save_gif(self, out: Path, fps: int = 4, frames: int | None = None, hold_s: float = 2.0,
                 progress: Callable[[int, int], None] | None = None) -> int:
        """Write the animation (the last frame held ``hold_s``); returns the number of frames drawn."""
        count = min(frames or self.frames, self.frames)
        order = list(range(count)) + [count - 1] * int(hold_s * fps)
        anim = FuncAnimation(self.fig, lambda i: self.draw(order[i]), frames=len(order), interval=1000 // fps)
        anim.save(str(out), writer=PillowWriter(fps=fps), progress_callback=progress)
        return count

    def save_png(self, out: Path, k: int) -> None:
        self.draw(k)
        self.fig.savefig(str(out))

    def close(self) -> None:
        plt.close(self.fig)


def render(trace: list[dict], grid: np.ndarray, goals: np.ndarray, out: Path, case: int | None = None,
           fps: int = 4) -> int:
    """Write the GIF of one trace; returns the number of frames (steps + the final configuration)."""
    renderer = Renderer([make_panel(trace, grid, case)], grid, goals)
    try:
        return renderer.save_gif(out, fps)
    finally:
        renderer.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dcc_core.render", description="traces -> animated GIF or PNG frame")
    ap.add_argument("trace")
    ap.add_argument("--instance", required=True, help=".npz with grid, starts, goals (dcc-swarm writes one)")
    ap.add_argument("--compare", nargs="+", default=[], metavar="TRACE", help="more traces, side by side")
    ap.add_argument("--labels", nargs="+", default=[], help="a title for each panel, in order")
    ap.add_argument("--case", type=int, default=None, help="the case to show (traces of several cases)")
    ap.add_argument("--fps", type=int, default=4)
    ap.add_argument("--until", type=int, default=None, metavar="STEP", help="stop the animation after this step")
    ap.add_argument("--frame", type=int, default=None, metavar="STEP", help="write this one step as a PNG")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    paths = [args.trace, *args.compare]
    if args.labels and len(args.labels) != len(paths):
        print(f"render: {len(args.labels)} labels for {len(paths)} traces", file=sys.stderr)
        return 2
    if args.fps < 1 or (args.until is not None and args.until < 0) or (args.frame is not None and args.frame < 0):
        print("render: --fps must be >= 1, --until and --frame >= 0", file=sys.stderr)
        return 2
    try:
        data = np.load(args.instance)
        grid, goals = data["grid"], data["goals"]
        labels = args.labels or [""] * len(paths)
        panels = [make_panel(read_trace(p), grid, args.case, label) for p, label in zip(paths, labels, strict=True)]
        renderer = Renderer(panels, grid, goals)
    except (OSError, KeyError, ValueError) as err:
        print(f"render: {err}", file=sys.stderr)
        return 2
    try:
        if args.frame is not None:
            renderer.save_png(Path(args.out), args.frame)
            print(f"wrote {args.out} (step {args.frame})")
        else:
            frames = renderer.save_gif(Path(args.out), args.fps, None if args.until is None else args.until + 1)
            print(f"wrote {args.out} ({frames} frames)")
    except OSError as err:
        print(f"render: {err}", file=sys.stderr)
        return 2
    finally:
        renderer.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

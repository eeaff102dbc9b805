"""The second half of `make demo`: RR-N2 on the swarm's instance, the animation, and the closing summary.

    .venv/bin/python scripts/demo_report.py --policy models/dcc_policy.pt --run out/demo/swarm --out out/demo

RUN is a `dcc-swarm` output directory (its summary.json, trace.jsonl, comm_steps.jsonl and instance.npz).
The same policy plays the same instance once more in process with the RR-N2 baseline (each agent asks its
two nearest neighbours in view; `dcc-eval --comm-mode rr-n2` does the same per case), and the two episodes
are drawn side by side with their request and reply edges (OUT/episode.gif; OUT/frame.png is the DCC
episode's busiest step). The summary sets the swarm's measured counts beside RR-N2's: what RR-N2 sends on
its own episode, and what it would have sent on DCC's (the same moves, two requests per agent with
neighbours in view). Message sizes come from the swarm's monitor, one size per kind, so RR-N2's bytes are
the bytes its messages would take on this swarm's wire.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dcc_core.data.trace import TraceWriter, read_trace
from dcc_core.evaluate import EpisodePolicy, PolicySpec, make_policy, run_case
from dcc_core.policy.protocol import RR_NUM_NEIGHBOURS
from dcc_core.render import Renderer, make_panel
from dcc_core.world.mapf import MAPFWorld, default_max_steps, fov_neighbours


class Ticking:
    """An EpisodePolicy that moves a progress bar one step per decision."""

    def __init__(self, policy: EpisodePolicy, bar: tqdm) -> None:
        self.policy, self.bar = policy, bar

    def reset(self, world: MAPFWorld) -> None:
        self.policy.reset(world)

    def act(self, world: MAPFWorld) -> tuple[np.ndarray, np.ndarray]:
        self.bar.update()
        return self.policy.act(world)


def fov_pairs(positions: np.ndarray) -> int:
    """Ordered (i, j) pairs in view: every agent sends each neighbour in view a request or a decline."""
    return sum(len(ids) for ids, _ in fov_neighbours(positions))


def message_sizes(comm_steps: Path) -> tuple[float, float]:
    """(bytes of a decline, bytes of a request with its reply) on the swarm's wire, from the monitor's steps."""
    rows = [json.loads(line) for line in comm_steps.read_text().splitlines() if line.strip()]
    counts = np.array([[r["declines"], r["replies"]] for r in rows], dtype=float)
    size, *_ = np.linalg.lstsq(counts, np.array([r["bytes"] for r in rows], dtype=float), rcond=None)
    return float(size[0]), float(size[1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="demo_report.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", required=True)
    ap.add_argument("--run", required=True, type=Path, help="the dcc-swarm output directory")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--tail", type=int, default=16, help="animate this many steps past the DCC episode's end")
    ap.add_argument("--fps", type=int, default=5)
    ap.add_argument("--max-steps", type=int, default=0, help="the swarm's step limit (0: the paper's)")
    args = ap.parse_args(argv)
    try:
        summary = json.loads((args.run / "summary.json").read_text())
        swarm_trace = read_trace(args.run / "trace.jsonl")
        instance = np.load(args.run / "instance.npz")
        grid, starts, goals = instance["grid"], instance["starts"], instance["goals"]
        decline_bytes, exchange_bytes = message_sizes(args.run / "comm_steps.jsonl")
    except (OSError, KeyError, ValueError) as err:
        print(f"demo_report: {args.run} is not a finished dcc-swarm run: {err}", file=sys.stderr)
        return 2
    case = int(summary.get("case", 0))
    args.out.mkdir(parents=True, exist_ok=True)

    limit = args.max_steps or default_max_steps(*grid.shape)
    with tqdm(total=limit, desc="RR-N2, same instance, in process", unit="step") as bar:
        policy = Ticking(make_policy(PolicySpec(args.policy, comm_mode="rr-n2")), bar)
        rr = run_case(policy, case, grid, starts, goals, record_trace=True, max_steps=limit)
        bar.total = bar.n
        bar.refresh()
    rr_path = args.out / "rr-n2_trace.jsonl"
    rr_path.unlink(missing_ok=True)
    writer = TraceWriter(rr_path)
    for step, positions, actions, rewards, requests, proposed in rr.trace or []:
        writer.write(case, step, positions, actions, rewards, [tuple(p) for p in requests], proposed)
    writer.close()

    dcc_panel = make_panel(swarm_trace, grid, case, f"DCC over ROS 2 ({len(goals)} agent processes)")
    rr_panel = make_panel(read_trace(rr_path), grid, case, "RR-N2, the same policy (in process)")
    renderer = Renderer([dcc_panel, rr_panel], grid, goals)
    try:
        busiest = int(np.argmax([len(r["requests"]) for r in swarm_trace]))
        renderer.save_png(args.out / "frame.png", busiest)
        frames = min(renderer.frames, dcc_panel.steps + 1 + args.tail)
        with tqdm(total=frames + 2 * args.fps, desc="rendering", unit="frame") as bar:
            renderer.save_gif(args.out / "episode.gif", args.fps, frames, progress=lambda i, n: bar.update())
    finally:
        renderer.close()

    # What RR-N2 would have asked on DCC's own episode: every agent its two nearest neighbours in view.
    would = sum(min(RR_NUM_NEIGHBOURS, len(ids)) for r in swarm_trace
                for ids, _ in fov_neighbours(np.asarray(r["positions"])))
    rr_declines = sum(fov_pairs(p) for _, p, *_ in rr.trace or []) - rr.requests
    rr_bytes = rr_declines * decline_bytes + rr.requests * exchange_bytes
    ok = "solved" if summary["success"] else "not solved"
    rr_ok = "solved" if rr.success else "not solved"
    width = 48
    print()
    print(f"{'':{width}}{'steps':>14}{'requests':>10}{'messages':>10}{'kB':>9}")
    print(f"{'DCC, this ROS 2 swarm (measured)':{width}}{ok + ' ' + str(summary['steps']):>14}"
          f"{summary['requests']:>10}{summary['messages']:>10}{summary['bytes'] / 1e3:>9.1f}")
    print(f"{'RR-N2, on its own episode (in process)':{width}}{rr_ok + ' ' + str(rr.steps):>14}"
          f"{rr.requests:>10}{rr_declines + 2 * rr.requests:>10}{rr_bytes / 1e3:>9.1f}")
    print(f"{'RR-N2, had it asked on the DCC episode':{width}}{'':>14}{would:>10}")
    print(f"\nrequests: (asker, asked) pairs, each answered by one reply (the paper's communication count); "
          f"messages: requests, replies and the small declines that let a neighbour stop waiting "
          f"({decline_bytes:.0f} B; a request and its reply {exchange_bytes:.0f} B).")
    print(f"demo: animation {args.out / 'episode.gif'}, busiest DCC step {args.out / 'frame.png'}, "
          f"swarm results {args.run / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

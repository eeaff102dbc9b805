#!/usr/bin/env python
"""The swarm's step time with the central shield against the distributed one, measured in one run.

For each N, runs `dcc-swarm` on case 0 of the project's 40x40 (or 80x80) test set, alternating `--shield cs-pibt`
(the simulator runs CS-PIBT) and `--shield distributed` (the agents agree over the shield topic), `--runs` times
each, and reports per shield the median over runs of the per-episode median step time (and p95), the shield's
messages per step beside DCC's, and the audited conflicts. Prints a markdown table and writes it (and the JSON
rows) under --out.

    .venv/bin/python scripts/bench_shield_swarm.py --agents 64 --runs 3 --max-steps 40
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT / ".venv" / "bin"
SHIELDS = ("cs-pibt", "distributed")


def run_once(policy: Path, test_set: Path, shield: str, steps: int, out: Path, domain: int) -> dict:
    env = {**os.environ, "ROS_DOMAIN_ID": str(domain)}
    cmd = [str(BIN / "dcc-swarm"), "--policy", str(policy), "--test-set", str(test_set), "--case", "0",
           "--max-steps", str(steps), "--shield", shield, "--start-timeout", "300", "--out", str(out)]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1800)
    if done.returncode != 0:
        raise RuntimeError(f"dcc-swarm --shield {shield} failed: {done.stdout[-2000:]}{done.stderr[-2000:]}")
    return json.loads((out / "summary.json").read_text())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", type=Path, default=ROOT / "models" / "dcc_policy.pt")
    ap.add_argument("--agents", type=int, nargs="+", default=[64])
    ap.add_argument("--map-size", type=int, default=40, choices=[40, 80])
    ap.add_argument("--max-steps", type=int, default=40)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--domain", type=int, default=73, help="ROS_DOMAIN_ID of the runs")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench_shield_swarm")
    args = ap.parse_args(argv)
    rows = []
    for n in args.agents:
        test_set = ROOT / "data" / "testsets" / f"{args.map_size}length_{n}agents_0.3density.pth.gz"
        if not test_set.is_file():
            print(f"bench_shield_swarm: no test set {test_set}", file=sys.stderr)
            return 2
        got: dict[str, list[dict]] = {s: [] for s in SHIELDS}
        for run in range(args.runs):
            for shield in SHIELDS:  # alternating, so a slow spell of the machine hits both
                summary = run_once(args.policy, test_set, shield, args.max_steps,
                                   args.out / f"{n}_{shield}_{run}", args.domain)
                got[shield].append(summary)
                print(f"{n} agents, {shield}, run {run}: median step {summary['step_time_ms']['median']:.0f} ms, "
                      f"{summary['steps']} steps", flush=True)
        for shield, runs in got.items():
            rows.append({
                "agents": n, "shield": shield, "runs": len(runs),
                "step_ms_median": statistics.median(r["step_time_ms"]["median"] for r in runs),
                "step_ms_p95": statistics.median(r["step_time_ms"]["p95"] for r in runs),
                "dcc_messages_per_step": statistics.median(r["messages"] / max(r["steps"], 1) for r in runs),
                "shield_messages_per_step": statistics.median(r.get("shield_messages_per_step", 0.0) for r in runs),
                "conflicts": sum(r.get("conflicts", 0) for r in runs),
            })
    lines = ["| agents | shield | runs | step ms, median | p95 | DCC messages / step | shield messages / step | "
             "conflicts |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['agents']} | {r['shield']} | {r['runs']} | {r['step_ms_median']:.0f} | "
                     f"{r['step_ms_p95']:.0f} | {r['dcc_messages_per_step']:.1f} | "
                     f"{r['shield_messages_per_step']:.1f} | {r['conflicts']} |")
    for n in args.agents:
        by = {r["shield"]: r for r in rows if r["agents"] == n}
        lines.append(f"\n{n} agents: distributed / central step time = "
                     f"{by['distributed']['step_ms_median'] / by['cs-pibt']['step_ms_median']:.2f}")
    table = "\n".join(lines)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.md").write_text(table + "\n")
    (args.out / "rows.json").write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

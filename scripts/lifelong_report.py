"""Lifelong runs (``dcc-eval --lifelong --json``) as one table: throughput of all agents, and of the agents outside
pockets.

    python scripts/lifelong_report.py out/lifelong/40x40-*-*.json

A seeded task is a random free cell of the agent's own connected component (as POGEMA's generator draws them),
so an agent whose start lies in a pocket of two free cells steps between them and reaches a goal every step.
The second throughput column leaves such agents (components of at most ``--pocket`` cells) out. Conflicts are the
shield's audit (executed moves the world's rules had to undo); they are not counted without a shield.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy import ndimage

from dcc_core.data import testsets


def pocket_agents(test_set: str, case: int, pocket: int) -> np.ndarray:
    grid, starts, _ = testsets.load(Path(test_set))[case]
    component, _ = ndimage.label(np.asarray(grid) == 0)
    sizes = np.bincount(component.ravel())
    return sizes[component[starts[:, 0], starts[:, 1]]] <= pocket


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--pocket", type=int, default=2, help="largest component counted as a pocket (cells)")
    args = parser.parse_args()
    print("| run | agents | steps | shield | throughput | agents in pockets | throughput outside pockets "
          "| requests per goal | conflicts | fewest goals of an agent |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for path in args.runs:
        r = json.loads(path.read_text())
        for case in r["per_case_lifelong"]:
            per_agent = np.array(case["goals_reached_per_agent"])
            pocket = pocket_agents(r["test_set"], case["case"], args.pocket)
            outside = per_agent[~pocket].sum() / r["steps"]
            shield = r["shield"] if r["policy"] != "expert" else "-"
            print(f"| {path.stem} | {r['num_agents']} | {r['steps']} | {shield} "
                  f"| {case['throughput']:.3f} | {int(pocket.sum())} | {outside:.3f} | {r['requests_per_goal']:.2f} "
                  f"| {r['conflicts'] if shield not in ('none', '-') else '-'} | {int(per_agent[~pocket].min())} |")


if __name__ == "__main__":
    main()

"""Our POGEMA runs beside the benchmark's published raw results, on the same maps and agent counts.

    python scripts/pogema_report.py --suite 01-random out/pogema/01-random-none.json out/pogema/01-random-cs-pibt.json
        [--metric CSR] [--methods DCC LaCAM SCRIMP ...]

Each input is a ``dcc-eval --pogema ... --json`` output (the benchmark's raw-data shape); the published
results are ``data/pogema/<suite>/published-mapf.json.gz`` (the pogema-benchmark repository's
``raw_data_MAPF/<suite>/<Method>.json``, reduced to CSR, ISR, SoC and makespan). Only the (map, agents) pairs
our runs cover enter a mean, for every method alike. Prints a markdown table: one row per agent count.
"""

from __future__ import annotations

import argparse
import gzip
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
COLUMNS = ("CSR", "ISR", "SoC", "makespan")


def published(suite: str) -> dict[str, dict[tuple[str, int], dict]]:
    with gzip.open(ROOT / "data" / "pogema" / suite / "published-mapf.json.gz", "rt") as fh:
        data = json.load(fh)
    cols = data["columns"]
    return {method: {(r[0], r[1]): dict(zip(cols[2:], r[2:], strict=True)) for r in rows}
            for method, rows in data["methods"].items()}


def ours(paths: list[Path]) -> dict[str, dict[tuple[str, int], dict]]:
    runs: dict[str, dict[tuple[str, int], dict]] = {}
    for path in paths:
        for r in json.loads(path.read_text()):
            key = (r["env_grid_search"]["map_name"], r["env_grid_search"]["num_agents"])
            runs.setdefault(r["algorithm"], {})[key] = r["metrics"]
    return runs


def table(suite: str, paths: list[Path], metric: str, methods: list[str] | None) -> str:
    mine = ours(paths)
    theirs = published(suite)
    keys = sorted(set.intersection(*(set(v) for v in mine.values())), key=lambda k: (k[1], k[0]))
    names = [*mine, *(methods or sorted(theirs))]
    everyone = {**mine, **theirs}
    counts = sorted({n for _, n in keys})
    lines = ["| agents | maps | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for n in counts:
        at = [k for k in keys if k[1] == n]
        cells = []
        for name in names:
            values = [everyone[name][k][metric] for k in at if k in everyone[name]]
            cells.append(f"{np.mean(values):.3f}" if len(values) == len(at) else "n/a")
        lines.append(f"| {n} | {len(at)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", type=Path, nargs="+", help="dcc-eval --pogema --json outputs")
    parser.add_argument("--suite", required=True, help="e.g. 01-random, 02-mazes")
    parser.add_argument("--metric", choices=COLUMNS, default="CSR")
    parser.add_argument("--methods", nargs="+", help="published methods to show (default all)")
    args = parser.parse_args()
    print(table(args.suite, args.runs, args.metric, args.methods), end="")


if __name__ == "__main__":
    main()

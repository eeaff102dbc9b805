#!/usr/bin/env python
"""The report of ``scripts/eval_policy.sh``: one markdown table per map size, the policy beside the paper.

Reads ``OUT/{mode}_{size}_{agents}.json`` (``dcc-eval --json``) and, where present, ``OUT/expert_{size}.md``
(``scripts/bench_expert.py``'s table), and prints per map size: the policy's success, average steps and
requests per comm mode, the paper's DCC steps and requests, and the expert's and plain PIBT's lines.

    .venv/bin/python scripts/eval_report.py OUT
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

# The paper's tables (average steps; communication times), density 0.3, 200 cases per setting.
PAPER_DCC_STEPS = {
    40: {4: 48.58, 8: 59.60, 16: 71.34, 32: 93.54, 64: 135.55},
    80: {4: 93.89, 8: 109.89, 16: 122.24, 32: 132.99, 64: 159.67, 128: 192.90},
}
PAPER_DCC_REQUESTS = {
    40: {4: 2.42, 8: 11.56, 16: 60.47, 32: 294.69, 64: 1811.33},
    80: {4: 1.06, 8: 5.75, 16: 24.98, 32: 126.69, 64: 562.11, 128: 2915.84},
}
RESULT_NAME = re.compile(r"^(?P<mode>[a-z0-9-]+)_(?P<size>\d+)_(?P<agents>\d+)\.json$")
# A row of bench_expert.py's table: | agents | cases (source) | method | success% | avg steps | ...
EXPERT_ROW = re.compile(r"^\| (?P<agents>\d+) \| (?P<cases>\d+)[^|]*\| (?P<method>[a-z+]+) \| (?P<success>[\d.]+)% "
                        r"\| (?P<steps>[\d.]+) \|")
METHOD_LABELS = {"lacam": "expert (LaCAM)", "pibt": "plain PIBT", "pibt+swap": "PIBT with swap"}


def load_results(out: Path) -> dict[int, dict[str, dict[int, dict]]]:
    """size -> mode -> agents -> dcc-eval record."""
    results: dict[int, dict[str, dict[int, dict]]] = {}
    for path in sorted(out.glob("*.json")):
        match = RESULT_NAME.match(path.name)
        if match is None:
            continue
        record = json.loads(path.read_text())
        results.setdefault(int(match["size"]), {}).setdefault(match["mode"], {})[int(match["agents"])] = record
    return results


def load_expert(path: Path) -> dict[str, dict[int, tuple[float, float, int]]]:
    """method -> agents -> (success %, avg steps, cases) from a bench_expert.py table."""
    rows: dict[str, dict[int, tuple[float, float, int]]] = {}
    for line in path.read_text().splitlines():
        match = EXPERT_ROW.match(line)
        if match:
            rows.setdefault(match["method"], {})[int(match["agents"])] = (
                float(match["success"]), float(match["steps"]), int(match["cases"]))
    return rows


def _cases(counts: list[int]) -> str:
    """"200 cases", or one count per agent column where they differ ("200/200/60/12 cases")."""
    return f"{counts[0] if len(set(counts)) == 1 else '/'.join(map(str, counts))} cases"


def _row(label: str, agents: list[int], values: dict[int, float], fmt: str) -> str:
    cells = [format(values[n], fmt) if n in values else "-" for n in agents]
    return f"| {label} | " + " | ".join(cells) + " |"


def table(size: int, modes: dict[str, dict[int, dict]], expert: dict[str, dict[int, tuple[float, float, int]]]) -> str:
    agents = sorted(set(PAPER_DCC_STEPS.get(size, {})) | {n for runs in modes.values() for n in runs})
    limits = sorted({r["max_steps"] for runs in modes.values() for r in runs.values()})
    lines = [f"{size}x{size}, density 0.3, step limit {'/'.join(map(str, limits))}", "",
             "| agents | " + " | ".join(map(str, agents)) + " |", "|---|" + "---|" * len(agents)]
    for mode, runs in modes.items():
        label = f"policy, {mode} ({_cases([runs[n]['cases'] for n in sorted(runs)])})"
        for key, name, fmt in (("success_rate", "success", ".3f"), ("avg_steps", "avg steps", ".2f"),
                               ("avg_requests", "avg requests", ".1f")):
            lines.append(_row(f"{label}: {name}", agents, {n: r[key] for n, r in runs.items()}, fmt))
    if size in PAPER_DCC_STEPS:
        lines.append(_row("paper DCC: avg steps", agents, PAPER_DCC_STEPS[size], ".2f"))
        lines.append(_row("paper DCC: avg requests", agents, PAPER_DCC_REQUESTS[size], ".2f"))
    for method, runs in expert.items():
        label = f"{METHOD_LABELS.get(method, method)} ({_cases([runs[n][2] for n in sorted(runs)])})"
        lines.append(_row(f"{label}: success", agents, {n: v[0] / 100 for n, v in runs.items()}, ".3f"))
        lines.append(_row(f"{label}: avg steps", agents, {n: v[1] for n, v in runs.items()}, ".2f"))
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    if len(argv) != 1 or not Path(argv[0]).is_dir():
        print("usage: scripts/eval_report.py OUT (a directory of eval_policy.sh results)", file=sys.stderr)
        return 2
    out = Path(argv[0])
    results = load_results(out)
    if not results:
        print(f"eval_report: no MODE_SIZE_AGENTS.json results in {out}", file=sys.stderr)
        return 1
    for size in sorted(results):
        expert_path = out / f"expert_{size}.md"
        expert = load_expert(expert_path) if expert_path.exists() else {}
        print(table(size, results[size], expert))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

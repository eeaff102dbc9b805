#!/usr/bin/env python
"""The report of ``scripts/eval_shield.sh``: per map size, success / average steps / requests of every run in OUT
(``dcc-eval --json`` records), one row per comm mode and shield setting, beside the paper's DCC row.

    .venv/bin/python scripts/shield_report.py OUT
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

# The paper's DCC row (average steps; communication times), density 0.3, 200 cases per setting.
PAPER_DCC = {
    40: {4: (48.58, 2.42), 8: (59.60, 11.56), 16: (71.34, 60.47), 32: (93.54, 294.69), 64: (135.55, 1811.33)},
    80: {4: (93.89, 1.06), 8: (109.89, 5.75), 16: (122.24, 24.98), 32: (132.99, 126.69), 64: (159.67, 562.11),
         128: (192.90, 2915.84)},
}


def label(record: dict) -> str:
    shield = record.get("shield", "none")
    if shield == "none":
        return f"{record['comm_mode']}, unshielded"
    top = ", top priority" if record.get("shield_top_priority") else ""
    rescue = record.get("shield_rescue_after", 0)
    rescue = f", rescue after {rescue}" if rescue else ", no rescue"
    return f"{record['comm_mode']}, {shield} (K={record.get('shield_stall_steps')}{top}{rescue})"


def main(out: Path) -> int:
    records = [json.loads(p.read_text()) for p in sorted(out.glob("*.json"))]
    records = [r for r in records if isinstance(r, dict) and "success_rate" in r]
    if not records:
        print(f"shield_report: no dcc-eval results in {out}", file=sys.stderr)
        return 1
    for size in sorted({r["map_size"] for r in records}):
        rows = [r for r in records if r["map_size"] == size]
        agents = sorted({r["num_agents"] for r in rows})
        print(f"\n{size}x{size}: success / average steps / requests (per episode: actions the shield changed, "
              "steps from rescue plans)\n")
        print("| run | cases | " + " | ".join(str(n) for n in agents) + " |")
        print("|---|---|" + "---|" * len(agents))
        by_label: dict[str, dict[int, dict]] = {}
        for r in rows:
            by_label.setdefault(label(r), {})[r["num_agents"]] = r
        for name, cells in by_label.items():
            cases = sorted({c["cases"] for c in cells.values()})
            text = []
            for n in agents:
                c = cells.get(n)
                if c is None:
                    text.append("-")
                    continue
                changes = (f" ({c['avg_shield_changes']:.0f}, {c.get('avg_shield_rescued_steps', 0.0):.1f})"
                           if c.get("shield", "none") != "none" else "")
                text.append(f"{c['success_rate']:.3f} / {c['avg_steps']:.1f} / {c['avg_requests']:.1f}{changes}")
            print(f"| {name} | {'/'.join(map(str, cases))} | " + " | ".join(text) + " |")
        paper = PAPER_DCC.get(size, {})
        if paper:
            print("| paper DCC: steps / requests | 200 | "
                  + " | ".join(f"{paper[n][0]:.1f} / {paper[n][1]:.1f}" if n in paper else "-" for n in agents) + " |")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        print("usage: scripts/shield_report.py OUT", file=sys.stderr)
        raise SystemExit(2)
    raise SystemExit(main(Path(sys.argv[1])))

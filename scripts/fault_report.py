#!/usr/bin/env python
"""Run the fault-injection suite (tests/test_faults.py) and print its figures as a markdown table.

    .venv/bin/python scripts/fault_report.py            # writes out/faults/report.jsonl and report.md
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    out = ROOT / "out" / "faults"
    out.mkdir(parents=True, exist_ok=True)
    report = out / "report.jsonl"
    report.unlink(missing_ok=True)
    env = dict(os.environ, DCC_FAULT_REPORT=str(report))
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           str(ROOT / "tests" / "test_faults.py")], env=env, cwd=ROOT)
    rows = [json.loads(line) for line in report.read_text().splitlines()] if report.exists() else []
    lines = ["| scenario | outcome | figures |", "|---|---|---|"]
    for row in rows:
        scenario = row.pop("scenario")
        lines.append(f"| {scenario} | survived | " + ", ".join(f"{k}: {v}" for k, v in row.items()) + " |")
    table = "\n".join(lines)
    print(table)
    (out / "report.md").write_text(table + "\n")
    return done.returncode


if __name__ == "__main__":
    sys.exit(main())

"""scripts/eval_policy.sh and its report: the policy's sets beside the paper's DCC row and the expert's lines."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

from .conftest import BIN

ROOT = Path(__file__).resolve().parents[1]


def test_eval_policy_reports_each_map_size_beside_the_paper(lively_policy: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval"
    specs = ["none 4 2", "dcc 80 4 1"]  # the old "MODE AGENTS N" (40x40) and "MODE SIZE AGENTS N"
    done = subprocess.run([str(ROOT / "scripts/eval_policy.sh"), str(lively_policy), str(out), *specs],
                          capture_output=True, text=True, timeout=600, env={**os.environ, "WORKERS": "1"})
    assert done.returncode == 0, done.stdout + done.stderr
    assert sorted(p.name for p in out.glob("*.json")) == ["dcc_80_4.json", "none_40_4.json"]
    bench = subprocess.run([str(BIN / "python"), str(ROOT / "scripts/bench_expert.py"), "--map-size", "80",
                            "--agents", "4", "--cases", "2", "--methods", "lacam", "pibt",
                            "--testsets", str(ROOT / "data/testsets")], capture_output=True, text=True, timeout=300)
    assert bench.returncode == 0, bench.stderr
    (out / "expert_80.md").write_text(bench.stdout)
    report = subprocess.run([str(BIN / "python"), str(ROOT / "scripts/eval_report.py"), str(out)],
                            capture_output=True, text=True, timeout=60)
    assert report.returncode == 0, report.stderr
    text = report.stdout
    assert "40x40, density 0.3, step limit 256" in text and "80x80, density 0.3, step limit 386" in text
    assert "| policy, none (2 cases): success |" in text and "| policy, dcc (1 cases): avg requests |" in text
    assert "| paper DCC: avg steps | 48.58 | 59.60 | 71.34 | 93.54 | 135.55 |" in text
    assert "| paper DCC: avg steps | 93.89 | 109.89 | 122.24 | 132.99 | 159.67 | 192.90 |" in text
    assert "| paper DCC: avg requests | 1.06 | 5.75 | 24.98 | 126.69 | 562.11 | 2915.84 |" in text
    expert_line = next(line for line in text.splitlines() if line.startswith("| expert (LaCAM) (2 cases): success"))
    assert expert_line.split(" | ")[1] == "1.000" and expert_line.endswith("| - | - | - | - | - |")
    assert "| plain PIBT (2 cases): avg steps |" in text


def test_eval_policy_refuses_a_bad_spec(tmp_path: Path, lively_policy: Path) -> None:
    done = subprocess.run([str(ROOT / "scripts/eval_policy.sh"), str(lively_policy), str(tmp_path), "dcc 4"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "is not \"MODE [SIZE] AGENTS N\"" in done.stderr

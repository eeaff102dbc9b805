#!/usr/bin/env python
"""A shield must never make a case worse than no shield: list every case the unshielded policy solves and the
shielded one does not.

    .venv/bin/python scripts/shield_guard.py [--policy PATH] [--shield cs-pibt] [--cases N] [--workers K]
        [--json OUT] [--no-progress] [SET ...]

SETs default to the project's test sets (data/testsets: 40x40 and 80x80) and validation sets (data/validation).
Each set runs twice through ``dcc_core.evaluate`` (the episode loop of ``dcc-eval``): unshielded, then with the
shield at its ``dcc-eval`` defaults. Prints each case the shield loses and a one-line summary; ``--json OUT``
writes the per-set lists ("-": to stdout, the summary then goes to stderr). Exit status 1 when the list is
not empty, 2 on a usage or input error.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from dcc_core.evaluate import PolicySpec, evaluate, load_sets
from dcc_core.planning.shield import SHIELDS, ShieldConfig

ROOT = Path(__file__).resolve().parents[1]

DEFAULT_SETS = ("data/testsets/40length_*agents_*.pth.gz", "data/testsets/80length_*agents_*.pth.gz",
                "data/validation/**/*.pth.gz")


def default_sets() -> list[Path]:
    return sorted({path for pattern in DEFAULT_SETS for path in ROOT.glob(pattern)})


def compare(plain: Sequence[dict], shielded: Sequence[dict]) -> list[dict]:
    """Per set (``dcc-eval`` records, the same sets and cases in both): the cases the unshielded run solves and
    the shielded one does not (``regressions``), and the other way round (``shield_only``, case numbers)."""
    out = []
    for p, s in zip(plain, shielded, strict=True):
        if p["test_set"] != s["test_set"] or len(p["per_case"]) != len(s["per_case"]):
            raise ValueError(f"records differ: {p['test_set']} ({p['cases']} cases) and {s['test_set']} "
                             f"({s['cases']} cases)")
        cases = list(zip(p["per_case"], s["per_case"], strict=True))
        out.append({
            "test_set": p["test_set"],
            "cases": len(cases),
            "unshielded_successes": sum(a["success"] for a, _ in cases),
            "shielded_successes": sum(b["success"] for _, b in cases),
            "regressions": [{"case": a["case"], "unshielded_steps": a["steps"], "shielded_steps": b["steps"]}
                            for a, b in cases if a["success"] and not b["success"]],
            "shield_only": [a["case"] for a, b in cases if b["success"] and not a["success"]],
        })
    return out


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="shield_guard", description=__doc__.split("\n\n")[0])
    parser.add_argument("sets", type=Path, nargs="*", help="test-set files (default: data/testsets and "
                        "data/validation, 40x40 and 80x80)")
    parser.add_argument("--policy", default=str(ROOT / "models" / "dcc_policy.pt"), help="TorchScript policy")
    parser.add_argument("--shield", choices=[s for s in SHIELDS if s != "none"], default="cs-pibt")
    parser.add_argument("--cases", type=_positive_int, help="only the first N cases of each set")
    parser.add_argument("--workers", type=_positive_int, default=os.cpu_count() or 1, help="processes")
    parser.add_argument("--json", help="write the result as JSON to this file ('-': stdout)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    paths = args.sets or default_sets()
    try:
        sets = load_sets(paths, args.cases)
        progress = not args.no_progress
        plain = evaluate(PolicySpec(args.policy), sets, args.workers, progress=progress)
        shielded = evaluate(PolicySpec(args.policy, shield=ShieldConfig(args.shield)), sets, args.workers,
                            progress=progress)
        per_set = compare(plain, shielded)
    except (ValueError, OSError) as error:
        message = f"{error.filename}: {error.strerror}" if isinstance(error, OSError) and error.strerror else error
        print(f"shield_guard: error: {message}", file=sys.stderr)
        return 2
    lost = sum(len(s["regressions"]) for s in per_set)
    cases = sum(s["cases"] for s in per_set)
    text = sys.stderr if args.json == "-" else sys.stdout
    for s in per_set:
        for r in s["regressions"]:
            print(f"{s['test_set']}: case {r['case']}: unshielded solved in {r['unshielded_steps']} steps, "
                  f"{args.shield} not in {r['shielded_steps']}", file=text)
    if args.json is not None:
        payload = json.dumps({"policy": args.policy, "shield": args.shield, "cases": cases, "regressions": lost,
                              "sets": per_set}, indent=1) + "\n"
        if args.json == "-":
            sys.stdout.write(payload)
        else:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(payload)
    print(f"shield_guard: {args.shield}: {lost} cases the unshielded policy solves and the shield does not, over "
          f"{cases} cases of {len(per_set)} set{'' if len(per_set) == 1 else 's'} (the shield alone solves "
          f"{sum(len(s['shield_only']) for s in per_set)})", file=text)
    return 1 if lost else 0


if __name__ == "__main__":
    raise SystemExit(main())

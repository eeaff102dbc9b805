#!/usr/bin/env python
"""Validation curve of a training run: each checkpoint's success on the validation sets, against its updates.

    .venv/bin/python scripts/validation_curve.py CKPT [CKPT ...] --out OUT [--test-set FILE ...] [--cases N]
        [--weights ema|model] [--baseline CKPT]

Every checkpoint (``dcc-train`` writes ``checkpoint.pt``; copies of it along a run make the curve) is judged with
``dcc_core.train.quick_eval`` (all cases of a set stepped together, comm mode dcc, unshielded): success rate,
average steps and requests per set. ``--baseline`` adds a reference checkpoint (the one the run started from) as a
dashed line. Writes OUT.json (one record per checkpoint and set) and OUT.png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SETS = [ROOT / "data/validation/seed11/40length_32agents_0.3density.pth.gz",
                ROOT / "data/validation/seed12/40length_64agents_0.3density.pth.gz"]


def judge(path: Path, weights: str, sets: list[Path], cases: int) -> dict:
    from dcc_core.data import testsets
    from dcc_core.train.export import net_from_checkpoint
    from dcc_core.train.quick_eval import evaluate_net

    checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    counters = checkpoint.get("counters", {})
    net = net_from_checkpoint(path, weights)
    results = {}
    for test_set in sets:
        r = evaluate_net(net, testsets.load(test_set)[:cases], "dcc")
        results[test_set.name] = r
        print(f"{path.name} ({counters.get('updates', '?')} updates): {test_set.name}: success {r['success']:.3f} "
              f"steps {r['avg_steps']:.1f} requests {r['avg_comm']:.1f}", flush=True)
    return {"checkpoint": str(path), "updates": counters.get("updates"), "wall_s": counters.get("wall_s"),
            "weights": weights, "sets": results}


def plot(records: list[dict], baseline: dict | None, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(records[0]["sets"])
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 3.6), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        points = sorted((r["updates"], r["sets"][name]["success"]) for r in records)
        ax.plot([u for u, _ in points], [s for _, s in points], marker="o", label="run")
        if baseline is not None:
            ax.axhline(baseline["sets"][name]["success"], linestyle="--", color="gray", label="start")
        ax.set_title(name.removesuffix(".pth.gz"))
        ax.set_xlabel("updates")
        ax.set_ylabel("success (validation, unshielded)")
        ax.set_ylim(0, 1)
        ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, required=True, help="OUT.json and OUT.png are written")
    ap.add_argument("--test-set", nargs="+", type=Path, default=DEFAULT_SETS)
    ap.add_argument("--cases", type=int, default=50, help="first N cases of each set (default 50)")
    ap.add_argument("--weights", choices=["ema", "model"], default="ema")
    ap.add_argument("--baseline", type=Path, help="the checkpoint the run started from (model weights)")
    args = ap.parse_args(argv)
    for path in [*args.checkpoints, *([args.baseline] if args.baseline else []), *args.test_set]:
        if not path.is_file():
            print(f"validation_curve: {path} does not exist", file=sys.stderr)
            return 2
    if args.cases < 1:
        print(f"validation_curve: --cases must be >= 1, got {args.cases}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    records = [judge(path, args.weights, args.test_set, args.cases) for path in args.checkpoints]
    baseline = judge(args.baseline, "model", args.test_set, args.cases) if args.baseline else None
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Path(f"{args.out}.json").write_text(json.dumps({"runs": records, "baseline": baseline}, indent=1))
    plot(records, baseline, Path(f"{args.out}.png"))
    print(f"wrote {args.out}.json and {args.out}.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""``dcc-train``: imitation, fine-tuning, Ape-X, export of the shipped policy, checkpoint compaction and averaging.

Every hyper-parameter of the chosen algorithm's dataclass is a flag (``--batch-size 64``; nested ones as
``--replay-capacity 4096``, ``--curriculum-window 20``); on ``--resume`` the checkpoint's config is used and
only the flags given on the command line override it.
"""

from __future__ import annotations

import argparse
import dataclasses
import faulthandler
import signal
import sys
from pathlib import Path
from typing import Any

from dcc_core.policy.protocol import COMM_MODES
from dcc_core.train.config import flag_name

ALGORITHMS = ("imitation", "finetune", "apex")


def _config_class(algorithm: str) -> type:
    from dcc_core.train import config as cfg

    return {"imitation": cfg.ImitationConfig, "finetune": cfg.FinetuneConfig, "apex": cfg.ApexConfig}[algorithm]


def _parse_bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean, got '{text}'")


def _flag_type(default: Any) -> Any:
    if isinstance(default, bool):
        return _parse_bool
    if isinstance(default, int):
        return int
    if isinstance(default, float):
        return float
    if isinstance(default, tuple):
        return lambda text: tuple(int(v) for v in text.split(",") if v)
    return str


def _add_config_flags(parser: argparse.ArgumentParser, instance: Any, prefix: str = "") -> None:
    """One flag per field of the config ``instance`` (its values are the defaults shown)."""
    for f in dataclasses.fields(instance):
        default = getattr(instance, f.name)
        if dataclasses.is_dataclass(default):
            _add_config_flags(parser, default, prefix + f.name + ".")
            continue
        parser.add_argument(flag_name(prefix + f.name), dest="cfg:" + prefix + f.name, type=_flag_type(default),
                            default=argparse.SUPPRESS, metavar=f.name.upper(), help=f"default {default!r}")


def config_flags(config: Any, prefix: str = "", default: Any = None) -> list[str]:
    """The flags that give ``config`` on the command line: one per field that differs from its default
    (nested ones prefixed), so that ``dcc-train ALGORITHM *config_flags(c)`` trains with ``c``."""
    flags: list[str] = []
    default = type(config)() if default is None else default
    for f in dataclasses.fields(config):
        value, base = getattr(config, f.name), getattr(default, f.name)
        if dataclasses.is_dataclass(value):
            flags += config_flags(value, prefix + f.name + ".", base)
        elif value != base:
            text = ",".join(str(v) for v in value) if isinstance(value, tuple) else str(value)
            flags += [flag_name(prefix + f.name), text]
    return flags


def _apply_overrides(config: Any, args: argparse.Namespace) -> Any:
    for key, value in vars(args).items():
        if not key.startswith("cfg:"):
            continue
        *path, name = key[4:].split(".")
        target = config
        for part in path:
            target = getattr(target, part)
        setattr(target, name, value)
    return config


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dcc-train", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for algorithm in ALGORITHMS:
        p = sub.add_parser(algorithm, help=f"train with {algorithm}")
        p.add_argument("--runs-dir", type=Path, default=Path("runs"), help="parent of the run folder")
        p.add_argument("--resume", type=Path, default=None, help="checkpoint to continue from")
        if algorithm == "imitation":
            p.add_argument("--init-from", type=Path, default=None, help="checkpoint whose weights start the run")
        if algorithm == "apex":
            p.add_argument("--address", default=None, help="Ray cluster address (default: local ray.init())")
        _add_config_flags(p, _config_class(algorithm)())
    p = sub.add_parser("export", help="TorchScript policy file from a training checkpoint")
    p.add_argument("checkpoint", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--comm-mode", default="dcc", choices=COMM_MODES)
    p.add_argument("--weights", default="model", choices=("model", "ema"), help="trained or averaged weights")
    p = sub.add_parser("quick-eval", help="batched check of a checkpoint on test sets (dcc-eval is the reference)")
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--test-set", type=Path, nargs="+", required=True)
    p.add_argument("--cases", type=int, default=None, help="first N cases of each set")
    p.add_argument("--comm-mode", default="dcc", choices=COMM_MODES)
    p.add_argument("--num-threads", type=int, default=2)
    p.add_argument("--weights", default="model", choices=("model", "ema"), help="trained or averaged weights")
    p = sub.add_parser("compact", help="small resumable checkpoint (model, curriculum, counters, config)")
    p.add_argument("checkpoint", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--weights", default="model", choices=("model", "ema"), help="trained or averaged weights")
    p = sub.add_parser("average", help="uniform average of several checkpoints' weights (compact checkpoint)")
    p.add_argument("checkpoints", type=Path, nargs="+")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--weights", default="model", choices=("model", "ema"), help="trained or averaged weights")
    return parser


def _stop(signum: int, _frame: object) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def install_stop_signals() -> None:
    """SIGTERM (kill, systemd, a batch scheduler) and SIGINT stop a run as Ctrl-C does: the training loop
    saves its checkpoint on the way out. SIGINT too, because a shell without job control starts
    background jobs (`nohup dcc-train ... &`) with SIGINT ignored."""
    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, signal.default_int_handler)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # `kill -USR1 <pid>` prints every thread's stack: long background runs can be inspected in place.
    faulthandler.register(signal.SIGUSR1)
    install_stop_signals()
    try:
        return _run(args)
    except ValueError as error:
        print(f"dcc-train: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dcc-train: interrupted", file=sys.stderr)
        return 130


def _run(args: argparse.Namespace) -> int:
    from dcc_core.train import config as cfg
    from dcc_core.train.common import load_checkpoint

    if args.command == "export":
        from dcc_core.train.export import export_checkpoint

        export_checkpoint(args.checkpoint, args.out, args.comm_mode, args.weights)
        print(f"wrote {args.out}")
        return 0
    if args.command == "quick-eval":
        import torch

        from dcc_core.data import testsets
        from dcc_core.train.export import net_from_checkpoint
        from dcc_core.train.quick_eval import evaluate_net

        torch.set_num_threads(args.num_threads)
        net = net_from_checkpoint(args.checkpoint, args.weights)
        for path in args.test_set:
            cases = testsets.load(path)[:args.cases]
            r = evaluate_net(net, cases, args.comm_mode)
            print(f"{path.name}: cases {r['cases']} success {r['success']:.3f} avg_steps {r['avg_steps']:.1f} "
                  f"avg_comm {r['avg_comm']:.1f} ({args.comm_mode})", flush=True)
        return 0
    if args.command == "average":
        from dcc_core.train.export import average_checkpoints

        size = average_checkpoints(args.checkpoints, args.out, args.weights)
        print(f"wrote {args.out} ({size / 1e6:.1f} MB, the mean of {len(args.checkpoints)} checkpoints)")
        return 0
    if args.command == "compact":
        from dcc_core.train.export import compact_checkpoint

        size = compact_checkpoint(args.checkpoint, args.out, args.weights)
        print(f"wrote {args.out} ({size / 1e6:.1f} MB)")
        return 0
    cls = _config_class(args.command)
    config = cfg.from_dict(cls, load_checkpoint(args.resume)["config"]) if args.resume else cls()
    config = _apply_overrides(config, args)
    cfg.check(config)
    run_dir = args.runs_dir / config.name
    if args.command == "imitation" and config.teacher == "shield":
        from dcc_core.train import shield_teacher

        shield_teacher.run(config, run_dir, resume=args.resume, init_from=args.init_from)
    elif args.command == "imitation":
        from dcc_core.train import imitation

        imitation.run(config, run_dir, resume=args.resume, init_from=args.init_from)
    elif args.command == "finetune":
        from dcc_core.train import finetune

        finetune.run(config, run_dir, resume=args.resume)
    else:
        from dcc_core.train import apex

        if args.address is not None:
            config.ray_address = args.address
        apex.run(config, run_dir, resume=args.resume)
    print(f"checkpoint: {run_dir / 'checkpoint.pt'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

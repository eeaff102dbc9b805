"""From a training checkpoint to the shipped artifacts: the TorchScript policy and a compact checkpoint."""

from __future__ import annotations

from pathlib import Path

import torch

from dcc_core.policy.model import DCCNet
from dcc_core.train.common import load_checkpoint, save_atomic

# What a compact checkpoint keeps: fp32 weights (~7.9 MB) and the small state. The optimizer moments and
# the target network (another 16 MB) are dropped; on resume Adam starts fresh and the target is re-synced
# from the model (QLearner.load_state_dict), which the runs' own full checkpoints do not need.
COMPACT_KEYS = ("kind", "config", "model", "curriculum", "counters", "updates", "rng", "lr_start_update")


WEIGHTS = {"model": "model", "ema": "ema_model"}  # --weights choice -> checkpoint key


def weights_of(state: dict, weights: str = "model") -> dict[str, torch.Tensor]:
    """The chosen weight set of a checkpoint: the trained ``model`` or its moving average ``ema``."""
    key = WEIGHTS[weights]
    if key not in state:
        raise ValueError(f"checkpoint has no {key!r} weights (train with --ema-decay to keep an average)")
    return state[key]


def net_from_checkpoint(path: Path | str, weights: str = "model") -> DCCNet:
    net = DCCNet()
    net.load_state_dict(weights_of(load_checkpoint(path), weights))
    return net.eval()


def export_checkpoint(checkpoint: Path | str, out: Path | str, comm_mode: str = "dcc", weights: str = "model") -> None:
    """TorchScript policy file (``dcc_core.policy.export_policy``) from a checkpoint's model weights."""
    from dcc_core.policy import export_policy

    Path(out).parent.mkdir(parents=True, exist_ok=True)
    export_policy(net_from_checkpoint(checkpoint, weights), str(out), comm_mode=comm_mode)


def compact_checkpoint(checkpoint: Path | str, out: Path | str, weights: str = "model") -> int:
    """Write the resumable compact form of a checkpoint (``weights`` become its model); returns its size."""
    state = load_checkpoint(checkpoint)
    return _write_compact(state, weights_of(state, weights), out)


def _write_compact(state: dict, model: dict[str, torch.Tensor], out: Path | str, **extra: object) -> int:
    """``state``'s small resumable part with ``model`` as its weights, written atomically; returns the size."""
    compact = {k: state[k] for k in COMPACT_KEYS if k in state}
    compact["model"] = {k: v.contiguous() for k, v in model.items()}
    compact["compact"] = True
    compact.update(extra)
    out = Path(out)
    save_atomic(compact, out)
    return out.stat().st_size


def average_checkpoints(checkpoints: list[Path | str], out: Path | str, weights: str = "model") -> int:
    """Uniform average of several checkpoints' weights (a "model soup" of one run's snapshots), written as a
    compact checkpoint that keeps the last one's config, curriculum and counters; returns its size."""
    if len(checkpoints) < 2:
        raise ValueError("average needs at least two checkpoints")
    states = [load_checkpoint(path) for path in checkpoints]
    models = [weights_of(state, weights) for state in states]
    keys = set(models[0])
    for path, model in zip(checkpoints, models, strict=True):
        if set(model) != keys:
            raise ValueError(f"{path} does not hold the same weights as {checkpoints[0]}")
    mean = {k: torch.stack([m[k].float() for m in models]).mean(0) for k in models[0]}
    return _write_compact(states[-1], mean, out, averaged_from=[str(p) for p in checkpoints])

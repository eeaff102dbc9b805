"""From a training checkpoint to the shipped artifacts: the TorchScript policy and a compact checkpoint."""

from __future__ import annotations

from pathlib import Path

import torch

from dcc_core.model import DCCNet
from dcc_core.train.common import load_checkpoint, save_atomic

# What a compact checkpoint keeps: fp32 weights (~7.9 MB) and the small state. The optimizer moments and
# the target network (another 16 MB) are dropped; on resume Adam starts fresh and the target is re-synced
# from the model (QLearner.load_state_dict), which the runs' own full checkpoints do not need.
COMPACT_KEYS = ("kind", "config", "model", "curriculum", "counters", "updates", "rng")


def net_from_checkpoint(path: Path | str) -> DCCNet:
    net = DCCNet()
    net.load_state_dict(load_checkpoint(path)["model"])
    return net.eval()


def export_checkpoint(checkpoint: Path | str, out: Path | str, comm_mode: str = "dcc") -> None:
    """TorchScript policy file (``dcc_core.policy.export_policy``) from a checkpoint's model weights."""
    from dcc_core.policy import export_policy

    Path(out).parent.mkdir(parents=True, exist_ok=True)
    export_policy(net_from_checkpoint(checkpoint), str(out), comm_mode=comm_mode)


def compact_checkpoint(checkpoint: Path | str, out: Path | str) -> int:
    """Write the resumable compact form of a checkpoint; returns its size in bytes."""
    state = load_checkpoint(checkpoint)
    compact = {k: state[k] for k in COMPACT_KEYS if k in state}
    compact["model"] = {k: v.contiguous() for k, v in state["model"].items()}
    compact["compact"] = True
    out = Path(out)
    save_atomic(compact, out)
    return out.stat().st_size


def load_weights_into(net: torch.nn.Module, checkpoint: Path | str) -> torch.nn.Module:
    net.load_state_dict(load_checkpoint(checkpoint)["model"])
    return net

"""One physical copy of a policy's weights for all processes of a machine.

Agent processes that each hold a private copy of the weights evict each other's from the CPU caches;
backed by one memory-mapped file, they read the same physical pages. Values, strides and alignment
are kept, so the outputs stay bit-identical.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import torch
from torch import Tensor


def share_weights(module: torch.jit.ScriptModule, directory: str | Path) -> Path:
    """Back every weight tensor of ``module`` (parameters and the per-agent layout) by one
    memory-mapped file in ``directory``, named by its content; returns the file. Processes that load
    the same policy and call this with the same directory map the same file. The caller owns
    ``directory`` (a run's output folder is a good place)."""
    tensors = list(module.parameters())
    tensors += _flatten(module.per_agent_weights) if hasattr(module, "per_agent_weights") else []
    spans, offsets, total = [], [], 0
    for t in tensors:
        if t.dtype != torch.float32 or t.numel() == 0:
            raise ValueError("share_weights: expected non-empty float32 weights")
        span = 1 + sum((size - 1) * stride for size, stride in zip(t.shape, t.stride(), strict=True))
        offsets.append(total)
        spans.append(span)
        total += -(-span // 16) * 16  # 64-byte aligned, as torch's own allocator aligns
    packed = torch.zeros(total)
    for t, off in zip(tensors, offsets, strict=True):
        torch.as_strided(packed, t.shape, t.stride(), off).copy_(t)
    digest = hashlib.sha256(packed.numpy().tobytes()).hexdigest()[:24]
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"dcc_weights_{digest}.f32"
    if not path.is_file() or path.stat().st_size != total * 4:
        tmp = directory / f".{path.name}.{os.getpid()}.tmp"
        packed.numpy().tofile(tmp)
        os.replace(tmp, path)  # atomic: other processes see the whole file or none
    shared = torch.from_file(str(path), shared=True, size=total, dtype=torch.float32)
    if not torch.equal(shared, packed):
        raise ValueError(f"share_weights: {path} does not hold this policy's weights")
    with torch.no_grad():
        for t, off in zip(tensors, offsets, strict=True):
            t.data = torch.as_strided(shared, t.shape, t.stride(), off)
    return path


def _flatten(weights: object) -> list[Tensor]:
    """Every tensor of a per-agent layout in field order: the named layout (``KernelWeights``) comes
    back from TorchScript as nested tuples; policy files written before it hold a flat list."""
    if isinstance(weights, Tensor):
        return [weights]
    if isinstance(weights, (tuple, list)):
        return [t for part in weights for t in _flatten(part)]
    raise TypeError(f"share_weights: unexpected {type(weights).__name__} in the per-agent weights")

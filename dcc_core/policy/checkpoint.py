"""Import a checkpoint in the authors' format into a DCC policy file.

The authors publish ``128000.pth``: a plain ``state_dict`` whose keys and shapes are exactly those of
:class:`dcc_core.policy.model.DCCNet`. ``dcc-import-checkpoint SRC.pth DST.pt [--comm-mode dcc]`` checks it key
by key and writes the TorchScript policy file that evaluation and the ROS agents load;
:func:`load_any_policy` does the same conversion in memory.
"""

from __future__ import annotations

import argparse
import pickle
import re
import sys
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from torch import Tensor

from dcc_core.policy.file import Policy, export_policy, is_torchscript_archive, load_policy, script_policy
from dcc_core.policy.model import COMM_MODES, DCCNet, count_parameters
from dcc_core.policy.per_agent import check_comm_mode

MAX_NAMED_KEYS = 12  # keep the one-line refusal readable for a completely foreign file


def expected_shapes() -> dict[str, tuple[int, ...]]:
    return {name: tuple(t.shape) for name, t in DCCNet().state_dict().items()}


def _named(keys: Sequence[str]) -> str:
    shown = ", ".join(keys[:MAX_NAMED_KEYS])
    return shown + (f" and {len(keys) - MAX_NAMED_KEYS} more" if len(keys) > MAX_NAMED_KEYS else "")


def check_state_dict(state_dict: Mapping[str, Tensor]) -> None:
    """ValueError naming every missing, unexpected, mis-shaped or non-float key."""
    expected = expected_shapes()
    missing = [k for k in expected if k not in state_dict]
    unexpected = sorted(k for k in state_dict if k not in expected)
    misshaped = [f"{k} {list(state_dict[k].shape)} (expected {list(shape)})" for k, shape in expected.items()
                 if k in state_dict and tuple(state_dict[k].shape) != shape]
    not_float = [f"{k} ({state_dict[k].dtype})" for k in expected
                 if k in state_dict and not state_dict[k].is_floating_point()]
    problems = []
    for label, keys in (("missing keys", missing), ("unexpected keys", unexpected),
                        ("mis-shaped keys", misshaped), ("non-float keys", not_float)):
        if keys:
            problems.append(f"{label}: {_named(keys)}")
    if problems:
        raise ValueError("state_dict does not match the DCC network: " + "; ".join(problems))


def read_state_dict(path: str | Path) -> dict[str, Tensor]:
    """Load a plain state_dict (tensors only; no code is unpickled)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist")
    if is_torchscript_archive(path):
        raise ValueError(f"{path} is a TorchScript file (already a policy?), not a state_dict")
    try:
        with warnings.catch_warnings():  # not a state_dict: our one-line error alone, without torch's notice
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            loaded = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, AttributeError) as error:
        # the weights-only unpickler's own reason, not torch's preamble advising to unpickle code
        refused = re.search(r"WeightsUnpickler error:\s*(\S[^\n]*)", str(error))
        reason = (f"the weights-only unpickler refused it ({refused.group(1).strip()})" if refused
                  else str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__)
        raise ValueError(f"{path} is not a PyTorch state_dict file: {reason}") from None
    if not isinstance(loaded, Mapping) or not all(isinstance(v, Tensor) for v in loaded.values()):
        what = type(loaded).__name__
        if isinstance(loaded, Mapping):
            what += " with non-tensor entries " + _named([str(k) for k, v in loaded.items()
                                                           if not isinstance(v, Tensor)])
        raise ValueError(f"{path} holds a {what}, not a plain state_dict of tensors")
    return {str(k): v for k, v in loaded.items()}


def net_from_state_dict(state_dict: Mapping[str, Tensor]) -> DCCNet:
    check_state_dict(state_dict)
    net = DCCNet()
    net.load_state_dict({k: v.to(torch.float32) for k, v in state_dict.items()})
    return net.eval()


def net_from_state_dict_file(path: str | Path) -> DCCNet:
    state_dict = read_state_dict(path)
    try:
        return net_from_state_dict(state_dict)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


def import_checkpoint(src: str | Path, dst: str | Path, comm_mode: str = "dcc") -> Path:
    """Convert the state_dict file ``src`` into the policy file ``dst``."""
    check_comm_mode(comm_mode)
    if Path(src).resolve() == Path(dst).resolve():
        raise ValueError(f"source and destination are the same file {src}")
    return export_policy(net_from_state_dict_file(src), dst, comm_mode)


def load_any_policy(path: str | Path, comm_mode: str = "dcc") -> Policy:
    """A policy file, or a state_dict in the authors' format (``128000.pth``) converted on the fly
    (``comm_mode`` applies to the latter only; a policy file keeps its own)."""
    path = Path(path)
    if path.is_file() and not is_torchscript_archive(path):
        return Policy(script_policy(net_from_state_dict_file(path), comm_mode), path)
    return load_policy(path)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="dcc-import-checkpoint",
        description="Convert a DCC state_dict in the authors' format (e.g. 128000.pth) into a TorchScript "
                    "policy file for dcc-eval and the ROS agents.")
    parser.add_argument("src", help="state_dict file (.pth)")
    parser.add_argument("dst", help="policy file to write (.pt)")
    parser.add_argument("--comm-mode", choices=COMM_MODES, default="dcc",
                        help="communication the policy file runs by default (default: dcc)")
    args = parser.parse_args(argv)
    try:
        out = import_checkpoint(args.src, args.dst, args.comm_mode)
    except ValueError as error:
        print(f"dcc-import-checkpoint: error: {error}", file=sys.stderr)
        return 1
    print(f"wrote {out} (comm_mode {args.comm_mode}, {count_parameters(DCCNet())} parameters)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

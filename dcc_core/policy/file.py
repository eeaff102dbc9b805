"""The DCC policy file: writing it, checking it, loading it.

The file is ``torch.jit.script`` of :class:`dcc_core.policy.per_agent.DCCPolicy` (the network, the per-agent
``propose`` / ``answer`` / ``decide`` and the batched ``step_batched``), so a robot needs only torch and
the file. ``dcc_policy.json`` inside the archive records format, version, comm mode, observation shape
and hidden size; the scripted module carries the same values as attributes, and loading checks that
both agree.
"""

from __future__ import annotations

import json
import warnings
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TypeVar

import torch
from torch import Tensor

from dcc_core.policy.model import COMM_MODES, HIDDEN_SIZE, DCCNet
from dcc_core.policy.per_agent import DCCPolicy, check_comm_mode
from dcc_core.policy.weight_sharing import share_weights
from dcc_core.world.grid import OBS_SHAPE

POLICY_FORMAT = "dcc-policy"
POLICY_FORMAT_VERSION = 1
METADATA_FILE = "dcc_policy.json"
POLICY_METHODS = ("propose", "answer", "decide", "step_batched")
_T = TypeVar("_T")

# torch >= 2.10 flags every torch.jit entry point as deprecated; TorchScript is still what a robot
# without Python dependencies can load, so we keep it and silence exactly that notice where we call it.
_JIT_DEPRECATION = r"`torch\.jit\.\w+` is deprecated"


@contextmanager
def _quiet_jit() -> Iterator[None]:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_JIT_DEPRECATION, category=DeprecationWarning)
        yield


def policy_metadata(comm_mode: str) -> dict[str, object]:
    return {"format": POLICY_FORMAT, "version": POLICY_FORMAT_VERSION, "comm_mode": comm_mode,
            "obs_shape": list(OBS_SHAPE), "hidden_size": HIDDEN_SIZE}


def script_policy(net: DCCNet, comm_mode: str = "dcc") -> torch.jit.ScriptModule:
    """TorchScript policy (in memory) with ``net``'s weights."""
    check_comm_mode(comm_mode)
    policy = DCCPolicy(comm_mode)
    policy.version = POLICY_FORMAT_VERSION
    policy.load_state_dict(net.state_dict())
    policy.eval()
    with _quiet_jit():
        return torch.jit.script(policy)


def export_policy(net: DCCNet, path: str | Path, comm_mode: str = "dcc") -> Path:
    """Write the TorchScript policy file for ``net`` (any DCCNet, e.g. a training snapshot)."""
    path = Path(path)
    scripted = script_policy(net, comm_mode)
    path.parent.mkdir(parents=True, exist_ok=True)
    scripted.save(str(path), _extra_files={METADATA_FILE: json.dumps(policy_metadata(comm_mode))})
    return path


def is_torchscript_archive(path: Path) -> bool:
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as archive:
        return any(name.endswith("/constants.pkl") or "/code/" in name for name in archive.namelist())


class Policy:
    """A loaded policy file: the TorchScript module, its metadata, and its methods.

    ``propose`` / ``answer`` / ``decide`` / ``step_batched`` are the module's (see :class:`DCCPolicy`);
    bad input raises a one-line ValueError instead of TorchScript's multi-line interpreter trace.
    Parameters are frozen (no autograd graph is ever built).
    """

    def __init__(self, module: torch.jit.ScriptModule, path: Path) -> None:
        self.module = module
        self.path = path
        self.comm_mode = str(module.comm_mode)
        self.version = int(module.version)
        self.obs_shape = tuple(int(s) for s in module.obs_shape)
        self.hidden_size = int(module.hidden_size)
        self.fov_radius = int(module.fov_radius)
        for parameter in module.parameters():
            parameter.requires_grad_(False)
        if hasattr(module, "prepare_per_agent"):  # files written before it existed prepare nothing
            module.prepare_per_agent()

    def propose(self, obs: Tensor, last_act: Tensor, nbr_offsets: Tensor, hidden: Tensor,
                comm_mode: str = "") -> tuple[Tensor, Tensor]:
        return _unwrap_jit_error(self.module.propose, obs, last_act, nbr_offsets, hidden, comm_mode)

    def answer(self, e_self: Tensor, req_msgs: Tensor, req_offsets: Tensor) -> Tensor:
        return _unwrap_jit_error(self.module.answer, e_self, req_msgs, req_offsets)

    def decide(self, e1_self: Tensor, reply_msgs: Tensor, reply_offsets: Tensor) -> tuple[int, Tensor, Tensor]:
        return _unwrap_jit_error(self.module.decide, e1_self, reply_msgs, reply_offsets)

    def step_batched(self, obs: Tensor, last_act: Tensor, positions: Tensor, hidden: Tensor,
                     comm_mode: str = "") -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return _unwrap_jit_error(self.module.step_batched, obs, last_act, positions, hidden, comm_mode)

    def state_dict(self) -> dict[str, Tensor]:
        return self.module.state_dict()

    def share_weights(self, directory: str | Path) -> Path:
        """Back the weights by one memory-mapped file in ``directory``, shared by every process that
        loads this policy (see :func:`dcc_core.policy.weight_sharing.share_weights`)."""
        return share_weights(self.module, directory)

    def __repr__(self) -> str:
        return f"Policy({str(self.path)!r}, comm_mode={self.comm_mode!r}, version={self.version})"


def _unwrap_jit_error(method: Callable[..., _T], *args: object) -> _T:
    try:
        return method(*args)
    except torch.jit.Error as error:
        # TorchScript re-raises our ValueError as torch.jit.Error whose last line is "builtins.ValueError: ..."
        last = str(error).strip().splitlines()[-1]
        prefix = "builtins.ValueError: "
        if last.startswith(prefix):
            raise ValueError(last[len(prefix):]) from None
        raise


def load_policy(path: str | Path) -> Policy:
    """Load a policy file written by :func:`export_policy`; one-line ValueError if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"policy file {path} does not exist")
    if not is_torchscript_archive(path):
        raise ValueError(f"{path} is not a TorchScript policy file (a state_dict such as the authors' "
                         f"128000.pth? convert it with dcc-import-checkpoint, or use load_any_policy)")
    extra = {METADATA_FILE: ""}
    try:
        with _quiet_jit():
            module = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    except RuntimeError as error:
        raise ValueError(f"{path} is not a loadable TorchScript file: {str(error).strip().splitlines()[0]}") from None
    if not extra[METADATA_FILE]:
        raise ValueError(f"{path} is a TorchScript file but not a DCC policy (no {METADATA_FILE} inside)")
    try:
        metadata = json.loads(extra[METADATA_FILE])
    except json.JSONDecodeError:
        raise ValueError(f"{path}: {METADATA_FILE} is not valid JSON") from None
    _check_metadata(path, metadata, module)
    return Policy(module, path)


def _check_metadata(path: Path, metadata: dict, module: torch.jit.ScriptModule) -> None:
    if metadata.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path} is not a DCC policy file (format {metadata.get('format')!r})")
    if metadata.get("version") != POLICY_FORMAT_VERSION:
        raise ValueError(f"{path} has policy format version {metadata.get('version')}, this dcc_core reads "
                         f"version {POLICY_FORMAT_VERSION}: re-export it")
    if list(metadata.get("obs_shape", [])) != list(OBS_SHAPE):
        raise ValueError(f"{path} expects observations of shape {metadata.get('obs_shape')}, "
                         f"this world gives {list(OBS_SHAPE)}")
    if metadata.get("comm_mode") not in COMM_MODES:
        raise ValueError(f"{path} records an unknown comm_mode {metadata.get('comm_mode')!r}")
    missing = [m for m in POLICY_METHODS if not hasattr(module, m)]
    if missing:
        raise ValueError(f"{path} lacks the policy method(s) {', '.join(missing)}")
    disagreeing = [k for k in ("comm_mode", "version", "obs_shape", "hidden_size")
                   if metadata.get(k) != _listed(getattr(module, k, None))]
    if disagreeing:
        raise ValueError(f"{path}: {METADATA_FILE} disagrees with the module on {', '.join(disagreeing)}")


def _listed(value: object) -> object:
    return list(value) if isinstance(value, (list, tuple)) else value

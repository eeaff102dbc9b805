"""The per-agent form of the DCC decision step, and the TorchScript policy file that carries it.

What one robot computes, split where messages cross the network (docs/interfaces.md):

1. ``propose(obs, last_act, nbr_offsets, hidden)`` -> ``(e, request_mask)``: own observation only;
   the robot sends ``e`` to every neighbour it requests.
2. ``answer(e_self, req_msgs, req_offsets)`` -> ``e1``: from the requests it received; it replies
   ``e1`` to each requester.
3. ``decide(e1_self, reply_msgs, reply_offsets)`` -> ``(action, q, hidden_next)``: from the replies.

No function sees another agent's observation or hidden state. :func:`per_agent_step` runs this for
every agent in one process, routing the messages, and is the exact baseline a ROS swarm (one process
per agent) is compared with: the same inputs give bit-identical outputs in any process on the same
machine and torch build (each agent's computation has fixed shapes and CPU kernels are deterministic;
we fix intra-op threads with :func:`configure_determinism` to rule out thread-count effects).

The policy file is ``torch.jit.script`` of :class:`DCCPolicy` (the network plus these methods and the
batched ``step_batched``), so a robot needs only torch and the file; ``dcc_policy.json`` inside the
archive records format, version, comm mode, observation shape and hidden size.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import warnings
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TypeVar

import torch
import torch.nn.functional as F
from torch import Tensor

from dcc_core.grid import FOV_RADIUS, FOV_SIZE, OBS_SHAPE
from dcc_core.model import COMM_MODES, DCCNet, offset_index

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


class DCCPolicy(DCCNet):
    """DCCNet plus the per-agent form; scripted into the policy file. Same state_dict keys as DCCNet."""

    def __init__(self, comm_mode: str = "dcc") -> None:
        super().__init__()
        _check_comm_mode(comm_mode)
        self.comm_mode = comm_mode
        self.version = POLICY_FORMAT_VERSION
        self.obs_shape = list(OBS_SHAPE)
        # im2col indices of the per-agent encoder's first layer (a constant, not a buffer: it stays
        # out of the state_dict, which must keep the authors' keys)
        self.obs_patches = _observation_patches()
        self.leaky_slope = float(self.obs_encoder[1].negative_slope)
        self.layer_norm_eps = float(self.comm.request_comm.norm.eps)
        self.per_agent_weights = _unprepared()  # prepare_per_agent(); derived from the weights, no state_dict entry
        obs_size, cells = OBS_SHAPE[0] * OBS_SHAPE[1] * OBS_SHAPE[2], OBS_SHAPE[1] * OBS_SHAPE[2]
        self.copy_cells = torch.arange(1, cells) * obs_size + FOV_RADIUS * (FOV_SIZE + 1)
        self.cell_stride = torch.tensor([FOV_SIZE, 1])

    def load_state_dict(self, *args, **kwargs):  # noqa: ANN002, ANN003, ANN201 (nn.Module's signature)
        result = super().load_state_dict(*args, **kwargs)
        self.per_agent_weights = _unprepared()  # rebuilt from the new weights at the next per-agent call
        return result

    def _mode(self, comm_mode: str) -> str:
        mode = comm_mode if comm_mode != "" else self.comm_mode
        if mode != "dcc" and mode != "rr-n2" and mode != "none":
            raise ValueError("comm_mode must be one of dcc, rr-n2, none; got '" + mode + "'")
        return mode

    def _check_messages(self, name: str, msgs: Tensor, offsets: Tensor) -> None:
        if msgs.dim() != 2 or msgs.shape[1] != self.hidden_size:
            raise ValueError(name + " messages must have shape (r, 256), got " + str(list(msgs.shape)))
        if list(offsets.shape) != [msgs.shape[0], 2]:
            raise ValueError(name + " offsets must have shape (" + str(msgs.shape[0]) + ", 2), got "
                             + str(list(offsets.shape)))
        self._check_offsets(name, offsets)

    def _check_offsets(self, name: str, offsets: Tensor) -> None:
        if offsets.is_floating_point():
            raise ValueError(name + " offsets must be integers, got " + str(offsets.dtype))
        if offsets.shape[0] > 0:
            chebyshev = offsets.abs().amax(1)
            nearest, farthest = torch.aminmax(chebyshev)
            if int(nearest) == 0 or int(farthest) > self.fov_radius:
                k = int(torch.nonzero((chebyshev > self.fov_radius) | (chebyshev == 0))[0, 0])
                raise ValueError(name + " offsets must be non-zero and within the field of view (radius "
                                 + str(self.fov_radius) + "), got (" + str(int(offsets[k, 0])) + ", "
                                 + str(int(offsets[k, 1])) + ") at row " + str(k))

    @torch.jit.export
    def propose(self, obs: Tensor, last_act: Tensor, nbr_offsets: Tensor, hidden: Tensor,
                comm_mode: str = "") -> tuple[Tensor, Tensor]:
        """obs (6,9,9), last_act (5,), nbr_offsets (k,2) = pos_neighbour - pos_self (ascending
        neighbour id), hidden (256,) -> (e (256,), request_mask (k,) bool). comm_mode "" = the file's."""
        mode = self._mode(comm_mode)
        if list(obs.shape) != self.obs_shape:
            raise ValueError("obs must have shape " + str(self.obs_shape) + ", got " + str(list(obs.shape)))
        if list(last_act.shape) != [self.num_actions]:
            raise ValueError("last_act must have shape [5], got " + str(list(last_act.shape)))
        if list(hidden.shape) != [self.hidden_size]:
            raise ValueError("hidden must have shape [256], got " + str(list(hidden.shape)))
        if nbr_offsets.dim() != 2 or nbr_offsets.shape[1] != 2:
            raise ValueError("nbr_offsets must have shape (k, 2), got " + str(list(nbr_offsets.shape)))
        self._check_offsets("neighbour", nbr_offsets)
        dtype = self.state.weight.dtype
        flat_obs = obs.to(dtype).reshape(1, -1)
        last_act = last_act.to(dtype).unsqueeze(0)
        hidden = hidden.unsqueeze(0)
        offsets = nbr_offsets.to(torch.long)
        num_nbrs = offsets.shape[0]
        if mode == "dcc" and num_nbrs > 0:
            # Decision causal unit: the raw observation and one copy per neighbour with its cell of
            # channel 0 zeroed, all with the same h; requests go where the greedy action changes.
            copies = flat_obs.expand(num_nbrs + 1, flat_obs.shape[1]).contiguous()
            # flat index of (copy s + 1, channel 0, dx + r, dy + r) = copy_cells[s] + dx * 9 + dy
            if num_nbrs <= self.copy_cells.shape[0]:
                base = self.copy_cells[:num_nbrs]
            else:  # more neighbours than FOV cells: only possible with repeated offsets
                base = torch.arange(1, num_nbrs + 1) * flat_obs.shape[1] + self.fov_radius * (self.fov_size + 1)
            copies.view(-1).index_fill_(0, torch.mv(offsets, self.cell_stride) + base, 0.0)
            h = self._embed(copies, last_act, hidden)
            temporary = self._q_per_agent(h).argmax(1)
            return h[0], temporary[1:] != temporary[0]
        e = self._embed(flat_obs, last_act, hidden)[0]
        request_mask = torch.zeros(num_nbrs, dtype=torch.bool, device=obs.device)
        if mode == "rr-n2" and num_nbrs > 0:
            dist2 = (offsets * offsets).sum(1)
            key = dist2 * num_nbrs + torch.arange(num_nbrs, device=obs.device)  # ties: ascending id
            chosen = torch.topk(key, min(self.rr_num_neighbours, num_nbrs), largest=False).indices
            request_mask[chosen] = True
        return e, request_mask

    @torch.jit.export
    def prepare_per_agent(self) -> None:
        """Lay out the weights for the per-agent functions' small GEMMs: each conv weight as an
        (out, in*9) matrix in patch order (kh, kw, c), the GRU's input weights split into the
        encoder's (768, 256) and the last action's (768, 5) columns, each stored transposed, so
        ``F.linear(x, w)`` = x @ w.t() multiplies by a contiguous matrix (MKL runs that 1.1-1.5x
        faster on 1-9 rows than by a transposed one) and the action need not be concatenated.
        (``F.linear``, not ``addmm``: TorchScript decomposes ``addmm`` into mm + add, which rounds
        differently from eager mode.) Not part of the state_dict and not differentiable.
        :class:`Policy` calls it at load; otherwise the first per-agent call does. Call it again after
        changing the weights in place (``load_state_dict`` resets it)."""
        operands: list[Tensor] = []
        for weight, bias in ((self.obs_encoder[0].weight, self.obs_encoder[0].bias),
                             (self.obs_encoder[2].weight, self.obs_encoder[2].bias),
                             (self.obs_encoder[4].weight, self.obs_encoder[4].bias),
                             (self.obs_encoder[6].weight, self.obs_encoder[6].bias)):
            if bias is None:
                raise ValueError("the observation encoder's convolutions must have biases")
            operands.append(weight.detach().permute(2, 3, 1, 0).reshape(-1, weight.shape[0]).contiguous().t())
            operands.append(bias.detach())
        gru = self.recurrent
        size = self.hidden_size
        weight_ih = gru.weight_ih.detach()
        operands += [weight_ih[:, :size].t().contiguous().t(), gru.weight_hh.detach().t().contiguous().t(),
                     weight_ih[:, size:].t().contiguous().t()]
        # The dueling head is linear: state + adv - mean(adv) is one (5, 256) map.
        adv_w, adv_b = self.adv.weight.detach(), self.adv.bias.detach()
        operands += [adv_w - adv_w.mean(0, keepdim=True) + self.state.weight.detach(),
                     adv_b - adv_b.mean() + self.state.bias.detach()]
        # Message rounds (13-24 request, 25-36 reply): norm, key+value of the message (one map), the per-offset
        # key+value table (position embedding included), query, head_agg, the update GRU.
        for layer in (self.comm.request_comm, self.comm.reply_comm):
            key_w, value_w = layer.message_key.weight.detach(), layer.message_value.weight.detach()
            embedded = layer.position_embeddings.weight.detach().t() + layer.position_embeddings.bias.detach()
            offset_table = torch.cat([F.linear(embedded, key_w[:, size:], layer.message_key.bias.detach()),
                                      F.linear(embedded, value_w[:, size:], layer.message_value.bias.detach())], 1)
            operands += [layer.norm.weight.detach(), layer.norm.bias.detach(),
                         torch.cat([key_w[:, :size], value_w[:, :size]], 0).t().contiguous().t(),
                         offset_table.contiguous(), layer.hidden_query.weight.detach(),
                         layer.hidden_query.bias.detach(), layer.head_agg.weight.detach(),
                         layer.head_agg.bias.detach(), layer.update.weight_ih.detach(),
                         layer.update.weight_hh.detach(), layer.update.bias_ih.detach(),
                         layer.update.bias_hh.detach()]
        self.per_agent_weights = operands

    def _prepared(self) -> list[Tensor]:
        """The per-agent weight layout, made on first use (a file loaded without :class:`Policy`)."""
        if self.per_agent_weights[0].numel() == 0:
            self.prepare_per_agent()
        return self.per_agent_weights

    def _embed(self, flat_obs: Tensor, last_act: Tensor, hidden: Tensor) -> Tensor:
        """flat_obs (b,486), last_act (1,5), hidden (1,256) -> e (b,256): ``recurrent(encode(obs,
        last_act), hidden)`` for b observations of one agent: the GRU cell's arithmetic (gates r, z,
        n as ``torch.gru_cell``), the hidden-state and last-action gates computed once for all b."""
        w = self._prepared()
        size = self.hidden_size
        action_gates = F.linear(last_act, w[10], self.recurrent.bias_ih)
        gates_x = F.linear(self._encode_few(flat_obs), w[8], action_gates)
        gates_h = F.linear(hidden, w[9], self.recurrent.bias_hh)
        reset_update = torch.sigmoid_(gates_x[:, :2 * size] + gates_h[:, :2 * size])
        new = torch.tanh_(torch.addcmul(gates_x[:, 2 * size:], gates_h[:, 2 * size:], reset_update[:, :size]))
        return torch.lerp(new, hidden, reset_update[:, size:])

    def _q_per_agent(self, h: Tensor) -> Tensor:
        """``q_values`` as the one linear map it is (laid out by :meth:`prepare_per_agent`)."""
        w = self._prepared()
        return F.linear(h, w[11], w[12])

    def _encode_few(self, flat_obs: Tensor) -> Tensor:
        """flat_obs (b, 486) = (b,6,9,9) flattened -> (b,256): ``encode_observations`` for the few
        observations of one agent, each conv as one GEMM on its patches (im2col).

        oneDNN's convolutions are tuned for large batches; on 1-9 observations MKL's GEMM is
        1.5-2.2x faster. Activations stay channels-last (h, w, c) and patch rows are ordered (kh, kw, c),
        so the patches of layers 2-3 are a strided view of the previous output (runs of 3*c
        contiguous floats) and the last conv reads that output as it is; the weights are laid out
        to match by :meth:`prepare_per_agent`. Same values as the batched encoder up to float
        rounding (another summation order).
        """
        w = self.per_agent_weights
        b = flat_obs.shape[0]
        patches = flat_obs.view(-1).index_select(0, self.obs_patches) if b == 1 else \
            flat_obs.index_select(1, self.obs_patches)
        x = F.leaky_relu_(F.linear(patches.view(b * 49, 54), w[0], w[1]), self.leaky_slope)
        x = F.leaky_relu_(F.linear(_patches(x, b, 7, 64), w[2], w[3]), self.leaky_slope)
        x = F.leaky_relu_(F.linear(_patches(x, b, 5, 128), w[4], w[5]), self.leaky_slope)
        return F.leaky_relu_(F.linear(x.view(b, 1728), w[6], w[7]), self.leaky_slope)

    @torch.jit.export
    def answer(self, e_self: Tensor, req_msgs: Tensor, req_offsets: Tensor) -> Tensor:
        """Request round at the receiver: e_self (256,), req_msgs (r,256) = the requesters' e,
        req_offsets (r,2) = pos_self - pos_requester -> e1 (256,) (= e_self when r == 0)."""
        self._check_messages("request", req_msgs, req_offsets)
        if req_msgs.shape[0] == 0:
            return e_self
        return self._attend_one(0, e_self, req_msgs, req_offsets)

    @torch.jit.export
    def decide(self, e1_self: Tensor, reply_msgs: Tensor, reply_offsets: Tensor) -> tuple[int, Tensor, Tensor]:
        """Reply round at the requester: reply_msgs (c,256) = e1 of whom it requested, reply_offsets
        (c,2) = pos_self - pos_replier -> (action, q (5,), hidden_next (256,))."""
        self._check_messages("reply", reply_msgs, reply_offsets)
        e2 = e1_self
        if reply_msgs.shape[0] > 0:
            e2 = self._attend_one(1, e1_self, reply_msgs, reply_offsets)
        q = self._q_per_agent(e2.unsqueeze(0))[0]
        return int(q.argmax()), q, e2

    def _attend_one(self, round_index: int, receiver: Tensor, msgs: Tensor, offsets: Tensor) -> Tensor:
        """One receiver's message round (= ``CommLayer.forward`` for one row with every slot valid), with the
        layer's key and value maps as one GEMM on the normalised messages plus a per-offset table (the
        position embedding is linear in the one-hot offset, so its share of every key and value is a row of
        an (81, 256) table laid out by :meth:`prepare_per_agent`)."""
        w = self._prepared()
        layer = 13 + 12 * round_index
        size = self.hidden_size
        heads = self.comm.request_comm.num_heads
        head_dim = self.comm.request_comm.head_dim
        r = msgs.shape[0]
        slots = offset_index(offsets.to(torch.long), self.fov_radius)
        normed = F.layer_norm(msgs.to(receiver.dtype), [size], w[layer], w[layer + 1], self.layer_norm_eps)
        key_value = F.linear(normed, w[layer + 2]) + w[layer + 3].index_select(0, slots)
        own = F.layer_norm(receiver.unsqueeze(0), [size], w[layer], w[layer + 1], self.layer_norm_eps)
        query = F.linear(own, w[layer + 4], w[layer + 5]).view(1, heads, head_dim)
        key = key_value[:, :heads * head_dim].view(r, heads, head_dim)
        value = key_value[:, heads * head_dim:].view(r, heads, head_dim)
        weights = torch.softmax((query * key).sum(-1) / math.sqrt(head_dim), dim=0)
        aggregated = (weights.unsqueeze(-1) * value).sum(0).reshape(1, heads * head_dim)
        return torch.gru_cell(F.linear(aggregated, w[layer + 6], w[layer + 7]), receiver.unsqueeze(0),
                              w[layer + 8], w[layer + 9], w[layer + 10], w[layer + 11])[0]

    @torch.jit.export
    def step_batched(self, obs: Tensor, last_act: Tensor, positions: Tensor, hidden: Tensor,
                     comm_mode: str = "") -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """= DCCNet.step: (actions (n,), q (n,5), requests (r,2) sorted, hidden_next (n,256))."""
        return self.step(obs, last_act, positions, hidden, self._mode(comm_mode))


def _patches(x: Tensor, b: int, size: int, channels: int) -> Tensor:
    """x (b*size*size, channels) channels-last activations -> (b*(size-2)^2, 9*channels) 3x3 patches,
    each row ordered (kh, kw, c): a strided view (kw and c are one contiguous run), copied once."""
    out = size - 2
    row = size * channels
    return x.as_strided([b, out, out, 3, 3 * channels], [size * row, row, channels, row, 1]).reshape(
        b * out * out, 9 * channels)


def _unprepared() -> list[Tensor]:
    return [torch.empty(0) for _ in range(37)]  # non-empty, so TorchScript infers List[Tensor]


def _observation_patches() -> Tensor:
    """Index of the first conv's 3x3 patches in a flattened (6,9,9) observation: row (h, w) of the
    (49, 54) patch matrix holds obs[c, h + kh, w + kw] in (kh, kw, c) order."""
    channels, size = OBS_SHAPE[0], OBS_SHAPE[1]
    out = size - 2
    h = torch.arange(out).view(out, 1, 1, 1, 1)
    w = torch.arange(out).view(1, out, 1, 1, 1)
    kh = torch.arange(3).view(1, 1, 3, 1, 1)
    kw = torch.arange(3).view(1, 1, 1, 3, 1)
    c = torch.arange(channels).view(1, 1, 1, 1, channels)
    return (c * size * size + (h + kh) * size + (w + kw)).reshape(-1)


def _check_comm_mode(comm_mode: str) -> None:
    if comm_mode not in COMM_MODES:
        raise ValueError(f"comm_mode must be one of {', '.join(COMM_MODES)}; got {comm_mode!r}")


def configure_determinism(num_threads: int = 1) -> None:
    """Fix what could make the same inputs give different bits: intra-op threads and op choice.

    Call once per process (ROS agent, evaluation worker, test) before the first step.
    """
    torch.set_num_threads(num_threads)
    torch.use_deterministic_algorithms(True)


def policy_metadata(comm_mode: str) -> dict[str, object]:
    return {"format": POLICY_FORMAT, "version": POLICY_FORMAT_VERSION, "comm_mode": comm_mode,
            "obs_shape": list(OBS_SHAPE), "hidden_size": DCCNet().hidden_size}


def script_policy(net: DCCNet, comm_mode: str = "dcc") -> torch.jit.ScriptModule:
    """TorchScript policy (in memory) with ``net``'s weights."""
    _check_comm_mode(comm_mode)
    policy = DCCPolicy(comm_mode)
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


def _is_torchscript_archive(path: Path) -> bool:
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
        """Back every weight tensor (parameters and the per-agent layouts) by one memory-mapped file in
        `directory`, named by its content, so that all processes of a machine that load the same policy
        use the same physical pages: the same cache lines. 16 agent processes with private copies evict
        each other's 12 MB of weights; one process cycling through 16 copies measured 1.5x slower per
        agent-step. Values, strides and 64-byte alignment are kept, so the outputs stay bit-identical.
        Returns the file; the caller owns `directory` (a run's output folder is a good place)."""
        tensors = list(self.module.parameters())
        tensors += list(self.module.per_agent_weights) if hasattr(self.module, "per_agent_weights") else []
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
    if not _is_torchscript_archive(path):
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
    attributes = {"comm_mode": module.comm_mode, "version": module.version,
                  "obs_shape": list(module.obs_shape), "hidden_size": module.hidden_size}
    disagreeing = [k for k, v in attributes.items() if metadata.get(k) != v]
    if disagreeing:
        raise ValueError(f"{path}: {METADATA_FILE} disagrees with the module on {', '.join(disagreeing)}")


def load_any_policy(path: str | Path, comm_mode: str = "dcc") -> Policy:
    """A policy file, or a state_dict in the authors' format (``128000.pth``) converted on the fly
    (``comm_mode`` applies to the latter only; a policy file keeps its own)."""
    path = Path(path)
    if path.is_file() and not _is_torchscript_archive(path):
        from dcc_core.checkpoint import net_from_state_dict_file  # checkpoint imports this module

        return Policy(script_policy(net_from_state_dict_file(path), comm_mode), path)
    return load_policy(path)


def _fov_neighbours(positions: Tensor, radius: int) -> tuple[Tensor, Tensor]:
    offsets = positions.unsqueeze(0) - positions.unsqueeze(1)  # [i, j] = pos_j - pos_i
    in_view = offsets.abs().amax(-1) <= radius
    in_view.fill_diagonal_(False)
    return offsets, in_view


def per_agent_step(policy: Policy | DCCPolicy | torch.jit.ScriptModule, obs: Tensor, last_act: Tensor,
                   positions: Tensor, hidden: Tensor, comm_mode: str = "") -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Every agent's propose / answer / decide in this process, messages routed by id.

    Same inputs and outputs as ``DCCNet.step`` / ``step_batched``: obs (n,6,9,9), last_act (n,5),
    positions (n,2), hidden (n,256) -> (actions (n,) long, q (n,5), requests (r,2) sorted,
    hidden_next (n,256)). ``policy``: a loaded :class:`Policy`, a scripted or an eager :class:`DCCPolicy`.
    Neighbours and senders are always taken in ascending id, as the ROS agents do.
    """
    num_agents = obs.shape[0]
    if positions.shape != (num_agents, 2) or last_act.shape[0] != num_agents or hidden.shape[0] != num_agents:
        raise ValueError(f"obs, last_act, positions and hidden must describe the same {num_agents} agents, got "
                         f"{list(obs.shape)}, {list(last_act.shape)}, {list(positions.shape)}, {list(hidden.shape)}")
    positions = positions.to(torch.long)
    offsets, in_view = _fov_neighbours(positions, int(policy.fov_radius))
    with torch.inference_mode():  # the outputs below are built outside it: ordinary tensors
        neighbours = [torch.nonzero(in_view[i]).flatten() for i in range(num_agents)]
        proposals = [policy.propose(obs[i], last_act[i], offsets[i, neighbours[i]], hidden[i], comm_mode)
                     for i in range(num_agents)]
        requested = [neighbours[i][proposals[i][1]].tolist() for i in range(num_agents)]
        requesters: list[list[int]] = [[] for _ in range(num_agents)]
        for i in range(num_agents):  # ascending i: each receiver's requesters come out sorted
            for j in requested[i]:
                requesters[j].append(i)
        e1 = []
        for j in range(num_agents):
            senders = requesters[j]
            e1.append(policy.answer(proposals[j][0], _stack([proposals[i][0] for i in senders], hidden),
                                    positions[j] - positions[senders].reshape(-1, 2)))
        actions, qs, hidden_next = [], [], []
        for i in range(num_agents):
            repliers = requested[i]
            action, q, h = policy.decide(e1[i], _stack([e1[j] for j in repliers], hidden),
                                         positions[i] - positions[repliers].reshape(-1, 2))
            actions.append(action)
            qs.append(q)
            hidden_next.append(h)
    pairs = [(i, j) for i in range(num_agents) for j in requested[i]]
    return (torch.tensor(actions, dtype=torch.long), torch.stack(qs),
            torch.tensor(pairs, dtype=torch.long).reshape(-1, 2), torch.stack(hidden_next))


# dcc_core.evaluate's name for it.
run_per_agent = per_agent_step


def _stack(vectors: list[Tensor], like: Tensor) -> Tensor:
    if not vectors:
        return like.new_zeros((0, like.shape[-1]))
    return torch.stack(vectors)

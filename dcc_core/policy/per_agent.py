"""The per-agent form of the DCC decision step: what one robot computes, as TorchScript kernels.

The step is split where messages cross the network (docs/interfaces.md, docs/reference.md):

1. ``propose(obs, last_act, nbr_offsets, hidden)`` -> ``(e, request_mask)``: own observation only;
   the robot sends ``e`` to every neighbour it requests.
2. ``answer(e_self, req_msgs, req_offsets)`` -> ``e1``: from the requests it received; it replies
   ``e1`` to each requester.
3. ``decide(e1_self, reply_msgs, reply_offsets)`` -> ``(action, q, hidden_next)``: from the replies.

No function sees another agent's observation or hidden state. The same inputs give bit-identical
outputs in any process on the same machine and torch build: each agent's computation has fixed shapes,
CPU kernels are deterministic, and :func:`configure_determinism` fixes the intra-op threads.

The kernels run one agent's few rows (1-9 observations, a handful of messages), where the batched
network's layouts are slow; :meth:`DCCPolicy.prepare_per_agent` lays the same weights out for them once,
as :class:`KernelWeights` (derived, never in the state_dict, which keeps the authors' keys).
"""

import math
from typing import NamedTuple  # no `from __future__ import annotations`: TorchScript must read the types

import torch
import torch.nn.functional as F
from torch import Tensor

from dcc_core.policy.model import COMM_MODES, DCCNet, offset_index
from dcc_core.world.grid import FOV_RADIUS, FOV_SIZE, OBS_SHAPE


class Affine(NamedTuple):
    """``F.linear(x, weight, bias)``; ``weight`` (out, in), often stored transposed (see prepare_per_agent)."""

    weight: Tensor
    bias: Tensor


class GRUWeights(NamedTuple):
    """The four tensors of a GRUCell, in ``torch.gru_cell``'s argument order."""

    weight_ih: Tensor
    weight_hh: Tensor
    bias_ih: Tensor
    bias_hh: Tensor


class EncoderWeights(NamedTuple):
    """Observation encoder, ``recurrent`` GRU and Q head, laid out for one agent's few observations."""

    conv1: Affine  # each conv as an (out, 9*in) matrix in patch order (kh, kw, c)
    conv2: Affine
    conv3: Affine
    conv4: Affine
    gru_obs: Tensor  # the recurrent cell's input weights: the encoder's (768, 256) columns ...
    gru_hidden: Tensor  # ... its hidden weights (768, 256) ...
    gru_action: Tensor  # ... and the previous action's (768, 5) columns (no concatenation needed)
    q: Affine  # the dueling head state + adv - mean(adv) is linear: one (5, 256) map


class RoundWeights(NamedTuple):
    """One message round (request or reply), laid out for one receiver."""

    norm: Affine  # LayerNorm's weight and bias
    message_key_value: Tensor  # (256, 256): message_key and message_value on the message, one GEMM
    offset_key_value: Tensor  # (81, 256): the position embedding's share of every key and value, biases included
    query: Affine
    head_agg: Affine
    update: GRUWeights


class KernelWeights(NamedTuple):
    encoder: EncoderWeights
    request: RoundWeights
    reply: RoundWeights


class DCCPolicy(DCCNet):
    """DCCNet plus the per-agent form; scripted into the policy file (``dcc_core.policy.file``, which adds
    the format ``version`` attribute). Same state_dict keys as DCCNet."""

    # TorchScript infers a NamedTuple attribute as a bare tuple; the annotation keeps its field names.
    per_agent_weights: KernelWeights

    def __init__(self, comm_mode: str = "dcc") -> None:
        super().__init__()
        check_comm_mode(comm_mode)
        self.comm_mode = comm_mode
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
        if mode not in self.comm_modes:
            raise ValueError("comm_mode must be one of " + ", ".join(self.comm_modes) + "; got '" + mode + "'")
        return mode

    def _check_messages(self, name: str, msgs: Tensor, offsets: Tensor) -> None:
        if msgs.dim() != 2 or msgs.shape[1] != self.hidden_size:
            raise ValueError(name + " messages must have shape (r, " + str(self.hidden_size) + "), got "
                             + str(list(msgs.shape)))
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
            raise ValueError("last_act must have shape [" + str(self.num_actions) + "], got "
                             + str(list(last_act.shape)))
        if list(hidden.shape) != [self.hidden_size]:
            raise ValueError("hidden must have shape [" + str(self.hidden_size) + "], got " + str(list(hidden.shape)))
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
        """Lay out the weights for the per-agent functions' small GEMMs (:class:`KernelWeights`).

        Each matrix is stored transposed-contiguous, so ``F.linear(x, w)`` = x @ w.t() multiplies by a
        contiguous matrix (MKL is faster on 1-9 rows that way than with a transposed one). ``F.linear``,
        not ``addmm``: TorchScript decomposes ``addmm`` into mm + add, which rounds differently from
        eager mode. Not part of the state_dict and not differentiable. :class:`Policy` calls it at load;
        otherwise the first per-agent call does. Call it again after changing the weights in place
        (``load_state_dict`` resets it)."""
        convs: list[Affine] = []
        for weight, bias in ((self.obs_encoder[0].weight, self.obs_encoder[0].bias),
                             (self.obs_encoder[2].weight, self.obs_encoder[2].bias),
                             (self.obs_encoder[4].weight, self.obs_encoder[4].bias),
                             (self.obs_encoder[6].weight, self.obs_encoder[6].bias)):
            if bias is None:
                raise ValueError("the observation encoder's convolutions must have biases")
            convs.append(Affine(weight.detach().permute(2, 3, 1, 0).reshape(-1, weight.shape[0]).contiguous().t(),
                                bias.detach()))
        size = self.hidden_size
        weight_ih = self.recurrent.weight_ih.detach()
        adv_w, adv_b = self.adv.weight.detach(), self.adv.bias.detach()
        encoder = EncoderWeights(
            convs[0], convs[1], convs[2], convs[3],
            gru_obs=weight_ih[:, :size].t().contiguous().t(),
            gru_hidden=self.recurrent.weight_hh.detach().t().contiguous().t(),
            gru_action=weight_ih[:, size:].t().contiguous().t(),
            q=Affine(adv_w - adv_w.mean(0, keepdim=True) + self.state.weight.detach(),
                     adv_b - adv_b.mean() + self.state.bias.detach()))
        rounds: list[RoundWeights] = []
        for layer in (self.comm.request_comm, self.comm.reply_comm):
            key_w, value_w = layer.message_key.weight.detach(), layer.message_value.weight.detach()
            # Linear(onehot(offset)) is a column of the embedding: its share of key and value is a table row.
            embedded = layer.position_embeddings.weight.detach().t() + layer.position_embeddings.bias.detach()
            offset_table = torch.cat([F.linear(embedded, key_w[:, size:], layer.message_key.bias.detach()),
                                      F.linear(embedded, value_w[:, size:], layer.message_value.bias.detach())], 1)
            rounds.append(RoundWeights(
                norm=Affine(layer.norm.weight.detach(), layer.norm.bias.detach()),
                message_key_value=torch.cat([key_w[:, :size], value_w[:, :size]], 0).t().contiguous().t(),
                offset_key_value=offset_table.contiguous(),
                query=Affine(layer.hidden_query.weight.detach(), layer.hidden_query.bias.detach()),
                head_agg=Affine(layer.head_agg.weight.detach(), layer.head_agg.bias.detach()),
                update=GRUWeights(layer.update.weight_ih.detach(), layer.update.weight_hh.detach(),
                                  layer.update.bias_ih.detach(), layer.update.bias_hh.detach())))
        self.per_agent_weights = KernelWeights(encoder, rounds[0], rounds[1])

    @torch.jit.export
    def is_prepared(self) -> bool:
        return self.per_agent_weights.encoder.conv1.weight.numel() > 0

    def _prepared(self) -> KernelWeights:
        """The per-agent weight layout, made on first use (a file loaded without :class:`Policy`)."""
        if not self.is_prepared():
            self.prepare_per_agent()
        return self.per_agent_weights

    def _embed(self, flat_obs: Tensor, last_act: Tensor, hidden: Tensor) -> Tensor:
        """flat_obs (b,486), last_act (1,5), hidden (1,256) -> e (b,256): ``recurrent(encode(obs,
        last_act), hidden)`` for b observations of one agent: the GRU cell's arithmetic (gates r, z,
        n as ``torch.gru_cell``), the hidden-state and last-action gates computed once for all b."""
        w = self._prepared().encoder
        size = self.hidden_size
        action_gates = F.linear(last_act, w.gru_action, self.recurrent.bias_ih)
        gates_x = F.linear(self._encode_few(flat_obs), w.gru_obs, action_gates)
        gates_h = F.linear(hidden, w.gru_hidden, self.recurrent.bias_hh)
        reset_update = torch.sigmoid_(gates_x[:, :2 * size] + gates_h[:, :2 * size])
        new = torch.tanh_(torch.addcmul(gates_x[:, 2 * size:], gates_h[:, 2 * size:], reset_update[:, :size]))
        return torch.lerp(new, hidden, reset_update[:, size:])

    def _q_per_agent(self, h: Tensor) -> Tensor:
        """``q_values`` as the one linear map it is (laid out by :meth:`prepare_per_agent`)."""
        q = self._prepared().encoder.q
        return F.linear(h, q.weight, q.bias)

    def _encode_few(self, flat_obs: Tensor) -> Tensor:
        """flat_obs (b, 486) = (b,6,9,9) flattened -> (b,256): ``encode_observations`` for the few
        observations of one agent, each conv as one GEMM on its patches (im2col).

        oneDNN's convolutions are tuned for large batches; on a few observations MKL's GEMM is faster.
        Activations stay channels-last (h, w, c) and patch rows are ordered (kh, kw, c), so the
        patches of layers 2-3 are a strided view of the previous output (runs of 3*c contiguous
        floats) and the last conv reads that output as it is; the weights are laid out to match by
        :meth:`prepare_per_agent`. Same values as the batched encoder up to float rounding (another
        summation order).
        """
        w = self.per_agent_weights.encoder
        b = flat_obs.shape[0]
        patches = flat_obs.view(-1).index_select(0, self.obs_patches) if b == 1 else \
            flat_obs.index_select(1, self.obs_patches)
        x = F.leaky_relu_(F.linear(patches.view(b * 49, 54), w.conv1.weight, w.conv1.bias), self.leaky_slope)
        x = F.leaky_relu_(F.linear(_patches(x, b, 7, 64), w.conv2.weight, w.conv2.bias), self.leaky_slope)
        x = F.leaky_relu_(F.linear(_patches(x, b, 5, 128), w.conv3.weight, w.conv3.bias), self.leaky_slope)
        return F.leaky_relu_(F.linear(x.view(b, 1728), w.conv4.weight, w.conv4.bias), self.leaky_slope)

    @torch.jit.export
    def answer(self, e_self: Tensor, req_msgs: Tensor, req_offsets: Tensor) -> Tensor:
        """Request round at the receiver: e_self (256,), req_msgs (r,256) = the requesters' e,
        req_offsets (r,2) = pos_self - pos_requester -> e1 (256,) (= e_self when r == 0)."""
        self._check_messages("request", req_msgs, req_offsets)
        if req_msgs.shape[0] == 0:
            return e_self
        return self._attend_one(self._prepared().request, e_self, req_msgs, req_offsets)

    @torch.jit.export
    def decide(self, e1_self: Tensor, reply_msgs: Tensor, reply_offsets: Tensor) -> tuple[int, Tensor, Tensor]:
        """Reply round at the requester: reply_msgs (c,256) = e1 of whom it requested, reply_offsets
        (c,2) = pos_self - pos_replier -> (action, q (5,), hidden_next (256,))."""
        self._check_messages("reply", reply_msgs, reply_offsets)
        e2 = e1_self
        if reply_msgs.shape[0] > 0:
            e2 = self._attend_one(self._prepared().reply, e1_self, reply_msgs, reply_offsets)
        q = self._q_per_agent(e2.unsqueeze(0))[0]
        return int(q.argmax()), q, e2

    def _attend_one(self, w: RoundWeights, receiver: Tensor, msgs: Tensor, offsets: Tensor) -> Tensor:
        """One receiver's message round (= ``CommLayer.forward`` for one row with every slot valid), with the
        layer's key and value maps as one GEMM on the normalised messages plus a row of the per-offset table."""
        size = self.hidden_size
        heads = self.comm.request_comm.num_heads
        head_dim = self.comm.request_comm.head_dim
        r = msgs.shape[0]
        slots = offset_index(offsets.to(torch.long), self.fov_radius)
        normed = F.layer_norm(msgs.to(receiver.dtype), [size], w.norm.weight, w.norm.bias, self.layer_norm_eps)
        key_value = F.linear(normed, w.message_key_value) + w.offset_key_value.index_select(0, slots)
        own = F.layer_norm(receiver.unsqueeze(0), [size], w.norm.weight, w.norm.bias, self.layer_norm_eps)
        query = F.linear(own, w.query.weight, w.query.bias).view(1, heads, head_dim)
        key = key_value[:, :heads * head_dim].view(r, heads, head_dim)
        value = key_value[:, heads * head_dim:].view(r, heads, head_dim)
        weights = torch.softmax((query * key).sum(-1) / math.sqrt(head_dim), dim=0)
        aggregated = (weights.unsqueeze(-1) * value).sum(0).reshape(1, heads * head_dim)
        update = w.update
        return torch.gru_cell(F.linear(aggregated, w.head_agg.weight, w.head_agg.bias), receiver.unsqueeze(0),
                              update.weight_ih, update.weight_hh, update.bias_ih, update.bias_hh)[0]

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


def _unprepared() -> KernelWeights:
    """A layout of empty tensors: what a policy holds until :meth:`DCCPolicy.prepare_per_agent`."""
    empty = torch.empty(0)
    pair = Affine(empty, empty)
    message_round = RoundWeights(pair, empty, empty, pair, pair, GRUWeights(empty, empty, empty, empty))
    return KernelWeights(EncoderWeights(pair, pair, pair, pair, empty, empty, empty, pair),
                         message_round, message_round)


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


def check_comm_mode(comm_mode: str) -> None:
    if comm_mode not in COMM_MODES:
        raise ValueError(f"comm_mode must be one of {', '.join(COMM_MODES)}; got {comm_mode!r}")


def configure_determinism(num_threads: int = 1) -> None:
    """Fix what could make the same inputs give different bits: intra-op threads and op choice.

    Call once per process (ROS agent, evaluation worker, test) before the first step.
    """
    torch.set_num_threads(num_threads)
    torch.use_deterministic_algorithms(True)

"""The DCC network with the authors' module names and state_dict keys, and its batched decision step.

One decision step (docs/reference.md, "One decision step"; docs/interfaces.md):
encoder + previous action + ``recurrent`` GRUCell -> ``e``; the decision causal unit picks whom each
agent requests (``dcc``), or the two nearest FOV neighbours (``rr-n2``), or nobody (``none``); a request
round (receivers attend over their requesters) and a reply round (requesters attend over whom they
requested) update ``e``; the dueling Q head on the result gives the action, and the result is the next
hidden state.

Everything here is TorchScript-compatible: ``dcc_core.policy.per_agent.DCCPolicy`` subclasses :class:`DCCNet`
so that the batched step travels in the same policy file as the per-agent form.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dcc_core.policy.protocol import COMM_MODES, HIDDEN_SIZE, RR_NUM_NEIGHBOURS
from dcc_core.world.grid import FOV_RADIUS, FOV_SIZE, NUM_ACTIONS, OBS_CHANNELS

NUM_HEADS = 4
HEAD_DIM = 32
POS_EMBED_DIM = 16
NUM_OFFSETS = FOV_SIZE * FOV_SIZE
NUM_PARAMETERS = 1_976_646


def offset_index(offsets: Tensor, fov_radius: int) -> Tensor:
    """One-hot index of relative positions (..., 2) -> (...,): ``(dx+r) + (2r+1)*(dy+r)`` (authors' layout)."""
    return (offsets[..., 0] + fov_radius) + (2 * fov_radius + 1) * (offsets[..., 1] + fov_radius)


def dueling_q(adv: Tensor, state: Tensor) -> Tensor:
    return state + adv - adv.mean(-1, keepdim=True)


class CommLayer(nn.Module):
    """One round of message passing: each receiver attends over its own (padded) set of senders.

    Keys/values come from ``[LayerNorm(e_sender), position_embeddings(onehot81(pos_recv - pos_sender))]``,
    the query from ``LayerNorm(e_receiver)``; 4 heads of 32, scores divided by sqrt(32); heads are
    concatenated, passed through ``head_agg`` and fed to the ``update`` GRUCell with the receiver's
    vector as its hidden state.
    """

    def __init__(self, hidden_size: int = HIDDEN_SIZE, num_heads: int = NUM_HEADS, head_dim: int = HEAD_DIM,
                 pos_embed_dim: int = POS_EMBED_DIM) -> None:
        super().__init__()
        self.fov_radius = FOV_RADIUS
        self.num_heads = num_heads
        self.head_dim = head_dim
        self.norm = nn.LayerNorm(hidden_size)
        self.position_embeddings = nn.Linear(NUM_OFFSETS, pos_embed_dim)
        self.message_key = nn.Linear(hidden_size + pos_embed_dim, num_heads * head_dim)
        self.message_value = nn.Linear(hidden_size + pos_embed_dim, num_heads * head_dim)
        self.hidden_query = nn.Linear(hidden_size, num_heads * head_dim)
        self.head_agg = nn.Linear(num_heads * head_dim, num_heads * head_dim)
        self.update = nn.GRUCell(num_heads * head_dim, hidden_size)

    def forward(self, receivers: Tensor, senders: Tensor, sender_offsets: Tensor, valid: Tensor) -> Tensor:
        """receivers (R,H), senders (R,K,H), sender_offsets (R,K) one-hot indices, valid (R,K) bool.

        Every row must have at least one valid sender (rows without any are not passed in: they keep
        their vector unchanged, as in the authors' code).
        """
        num_recv, num_slots = valid.shape
        query = self.hidden_query(self.norm(receivers)).view(num_recv, 1, self.num_heads, self.head_dim)
        # Linear(onehot(idx)) == column idx of the weight + bias, exactly (the other products are 0).
        pos_embed = self.position_embeddings.weight.t()[sender_offsets] + self.position_embeddings.bias
        message_in = torch.cat([self.norm(senders), pos_embed], dim=-1)
        key = self.message_key(message_in).view(num_recv, num_slots, self.num_heads, self.head_dim)
        value = self.message_value(message_in).view(num_recv, num_slots, self.num_heads, self.head_dim)
        scores = (query * key).sum(-1) / math.sqrt(self.head_dim)
        scores = scores.masked_fill(~valid.unsqueeze(-1), float("-inf"))
        weights = torch.softmax(scores, dim=1)
        aggregated = (weights.unsqueeze(-1) * value).sum(1).reshape(num_recv, self.num_heads * self.head_dim)
        return self.update(self.head_agg(aggregated), receivers)

    def message_round(self, vectors: Tensor, receivers: Tensor, senders: Tensor, positions: Tensor) -> Tensor:
        """Update ``vectors`` (N,H) of every receiver from its senders; (receivers[p], senders[p]) are the
        P distinct message edges as flat agent indices, positions (N,2). Senders of one receiver are
        padded into slots in ascending id, which is also the order of the per-agent form."""
        num_vectors = vectors.shape[0]
        order = torch.argsort(receivers * num_vectors + senders)
        recv = receivers[order]
        send = senders[order]
        counts = torch.bincount(recv, minlength=num_vectors)
        recv_ids = torch.nonzero(counts).squeeze(1)
        num_slots = int(counts.max())
        row_of = torch.full((num_vectors,), -1, dtype=torch.long, device=vectors.device)
        row_of[recv_ids] = torch.arange(recv_ids.numel(), device=vectors.device)
        starts = torch.cumsum(counts, 0) - counts
        slot = torch.arange(recv.numel(), device=vectors.device) - starts[recv]
        row = row_of[recv]
        slot_sender = torch.zeros((recv_ids.numel(), num_slots), dtype=torch.long, device=vectors.device)
        slot_sender[row, slot] = send
        slot_offset = torch.zeros_like(slot_sender)
        slot_offset[row, slot] = offset_index(positions[recv] - positions[send], self.fov_radius)
        valid = torch.zeros((recv_ids.numel(), num_slots), dtype=torch.bool, device=vectors.device)
        valid[row, slot] = True
        updated = self.forward(vectors[recv_ids], vectors[slot_sender], slot_offset, valid)
        return vectors.index_copy(0, recv_ids, updated)


class CommBlock(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.request_comm = CommLayer()
        self.reply_comm = CommLayer()


class DCCNet(nn.Module):
    """The DCC Q-network; state_dict keys equal those of the authors' ``128000.pth``."""

    def __init__(self) -> None:
        super().__init__()
        # Plain int attributes (TorchScript cannot read module-level globals).
        self.hidden_size = HIDDEN_SIZE
        self.obs_channels = OBS_CHANNELS
        self.fov_radius = FOV_RADIUS
        self.fov_size = FOV_SIZE
        self.num_actions = NUM_ACTIONS
        self.rr_num_neighbours = RR_NUM_NEIGHBOURS
        self.comm_modes = list(COMM_MODES)
        self.obs_encoder = nn.Sequential(
            nn.Conv2d(OBS_CHANNELS, 64, 3, 1), nn.LeakyReLU(0.2),
            nn.Conv2d(64, 128, 3, 1), nn.LeakyReLU(0.2),
            nn.Conv2d(128, 192, 3, 1), nn.LeakyReLU(0.2),
            nn.Conv2d(192, HIDDEN_SIZE, 3, 1), nn.LeakyReLU(0.2),
            nn.Flatten(),
        )
        self.recurrent = nn.GRUCell(HIDDEN_SIZE + NUM_ACTIONS, HIDDEN_SIZE)
        self.comm = CommBlock()
        self.adv = nn.Linear(HIDDEN_SIZE, NUM_ACTIONS)
        self.state = nn.Linear(HIDDEN_SIZE, 1)

    # ---- building blocks shared by the batched and the per-agent form ----

    def q_values(self, hidden: Tensor) -> Tensor:
        return dueling_q(self.adv(hidden), self.state(hidden))

    def encode_observations(self, obs: Tensor) -> Tensor:
        """obs (N,6,9,9) -> (N,256): ``obs_encoder``, with its last conv computed as what it is here.

        The last conv sees a 3x3 input with a 3x3 kernel and no padding, i.e. it is a Linear(1728 -> 256)
        on the flattened input; oneDNN's conv is slower on it than the GEMM (and pathologically slow for
        batches of 2-9, the per-agent case), so we run the same weights as a linear map.
        """
        x = self.obs_encoder[1](self.obs_encoder[0](obs))
        x = self.obs_encoder[3](self.obs_encoder[2](x))
        x = self.obs_encoder[5](self.obs_encoder[4](x))
        last_conv = self.obs_encoder[6]
        x = F.linear(x.flatten(1), last_conv.weight.flatten(1), last_conv.bias)
        return self.obs_encoder[7](x)

    def encode(self, obs: Tensor, last_act: Tensor) -> Tensor:
        """obs (N,6,9,9), last_act (N,5) -> GRU input (N,261)."""
        return torch.cat([self.encode_observations(obs), last_act], dim=1)

    def initial_hidden(self, num_agents: int) -> Tensor:
        return torch.zeros((num_agents, self.hidden_size), dtype=self.state.weight.dtype,
                           device=self.state.weight.device)

    # ---- batched form ----

    def fov_mask(self, positions: Tensor, agent_mask: Tensor) -> Tensor:
        """(B,n,n) bool: j in i's field of view, j != i, both real agents."""
        offsets = positions.unsqueeze(1) - positions.unsqueeze(2)  # [b, i, j] = pos_j - pos_i
        fov = offsets.abs().amax(-1) <= self.fov_radius
        num_agents = positions.shape[1]
        not_self = ~torch.eye(num_agents, dtype=torch.bool, device=positions.device)
        return fov & not_self & agent_mask.unsqueeze(2) & agent_mask.unsqueeze(1)

    def nearest_requests(self, positions: Tensor, fov: Tensor) -> Tensor:
        """RR-N2: each agent requests its two nearest FOV neighbours (squared Euclidean distance,
        ties by ascending id, fewer if it has fewer)."""
        num_agents = positions.shape[1]
        offsets = positions.unsqueeze(1) - positions.unsqueeze(2)
        dist2 = (offsets * offsets).sum(-1)
        ids = torch.arange(num_agents, device=positions.device)
        # A unique integer key per candidate orders by distance, then by id; non-neighbours sort last.
        key = torch.where(fov, dist2 * num_agents + ids, torch.full_like(dist2, 2**62))
        chosen = torch.topk(key, min(self.rr_num_neighbours, num_agents), dim=-1, largest=False).indices
        selected = torch.zeros_like(fov).scatter_(-1, chosen, True)
        return selected & fov

    def communicate(self, e: Tensor, positions: Tensor, request_mask: Tensor) -> Tensor:
        """Request and reply rounds. e (B*n,H), positions (B,n,2), request_mask (B,n,n) [b,i,j]: i
        requests j. Returns e2 (B*n,H)."""
        pairs = torch.nonzero(request_mask)
        if pairs.shape[0] == 0:
            return e
        num_agents = request_mask.shape[1]
        requester = pairs[:, 0] * num_agents + pairs[:, 1]
        receiver = pairs[:, 0] * num_agents + pairs[:, 2]
        flat_positions = positions.reshape(-1, 2)
        e1 = self.comm.request_comm.message_round(e, receiver, requester, flat_positions)
        return self.comm.reply_comm.message_round(e1, requester, receiver, flat_positions)

    def _check_batch(self, obs: Tensor, last_act: Tensor, positions: Tensor, hidden: Tensor) -> None:
        if obs.dim() != 5 or obs.shape[2] != self.obs_channels or obs.shape[3] != self.fov_size \
                or obs.shape[4] != self.fov_size:
            raise ValueError("obs must have shape (B, n, 6, 9, 9), got " + str(list(obs.shape)))
        batch, num_agents = obs.shape[0], obs.shape[1]
        if list(last_act.shape) != [batch, num_agents, self.num_actions]:
            raise ValueError("last_act must have shape (B, n, 5) = " + str([batch, num_agents, self.num_actions])
                             + ", got " + str(list(last_act.shape)))
        if list(positions.shape) != [batch, num_agents, 2]:
            raise ValueError("positions must have shape (B, n, 2) = " + str([batch, num_agents, 2])
                             + ", got " + str(list(positions.shape)))
        if positions.is_floating_point():
            raise ValueError("positions must be an integer tensor, got " + str(positions.dtype))
        if list(hidden.shape) != [batch, num_agents, self.hidden_size]:
            raise ValueError("hidden must have shape (B, n, 256) = " + str([batch, num_agents, self.hidden_size])
                             + ", got " + str(list(hidden.shape)))

    @torch.jit.export
    def forward_batch(self, obs: Tensor, last_act: Tensor, positions: Tensor, hidden: Tensor,
                      agent_mask: Tensor | None = None, request_mask: Tensor | None = None,
                      comm_mode: str = "dcc") -> tuple[Tensor, Tensor, Tensor]:
        """One decision step of B independent environments with n (padded) agents each.

        obs (B,n,6,9,9) float (bool is converted), last_act (B,n,5), positions (B,n,2) integer,
        hidden (B,n,256), agent_mask (B,n) bool (False = padding; None = all real),
        request_mask (B,n,n) bool, [b,i,j] = i requests j: when given (training replays the actor's
        masks) it is used as is and comm_mode is ignored; when None it is computed by comm_mode.
        Returns q (B,n,5), hidden_next (B,n,256) (both zero for padding agents) and the request mask
        used. Differentiable; the causal unit's argmax is not (and needs no gradient).
        """
        self._check_batch(obs, last_act, positions, hidden)
        batch, num_agents = obs.shape[0], obs.shape[1]
        dtype = self.state.weight.dtype
        if agent_mask is None:
            agent_mask = torch.ones((batch, num_agents), dtype=torch.bool, device=obs.device)
        elif list(agent_mask.shape) != [batch, num_agents] or agent_mask.dtype != torch.bool:
            raise ValueError("agent_mask must be a bool tensor of shape (B, n) = " + str([batch, num_agents])
                             + ", got " + str(agent_mask.dtype) + " " + str(list(agent_mask.shape)))
        fov = self.fov_mask(positions, agent_mask)
        num_flat = batch * num_agents
        flat_obs = obs.reshape(num_flat, self.obs_channels, self.fov_size, self.fov_size).to(dtype)
        flat_last_act = last_act.reshape(num_flat, self.num_actions).to(dtype)
        flat_hidden = hidden.reshape(num_flat, self.hidden_size)

        if request_mask is None and comm_mode == "dcc":
            # Decision causal unit: one encoder/GRU pass over the raw observations and, for every FOV
            # pair (b, i, j), a copy of i's observation with j's cell of channel 0 zeroed.
            pairs = torch.nonzero(fov)
            source = pairs[:, 0] * num_agents + pairs[:, 1]
            cell = (positions[pairs[:, 0], pairs[:, 2]] - positions[pairs[:, 0], pairs[:, 1]]) + self.fov_radius
            masked_obs = flat_obs[source]
            masked_obs[torch.arange(pairs.shape[0]), 0, cell[:, 0], cell[:, 1]] = 0.0
            all_hidden = self.recurrent(
                self.encode(torch.cat([flat_obs, masked_obs]), torch.cat([flat_last_act, flat_last_act[source]])),
                torch.cat([flat_hidden, flat_hidden[source]]))
            e = all_hidden[:num_flat]
            with torch.no_grad():
                temporary = self.q_values(all_hidden).argmax(1)
                changed = temporary[num_flat:] != temporary[source]
            request_mask = torch.zeros_like(fov)
            chosen = pairs[changed]
            request_mask[chosen[:, 0], chosen[:, 1], chosen[:, 2]] = True
        else:
            e = self.recurrent(self.encode(flat_obs, flat_last_act), flat_hidden)
            if request_mask is None:
                if comm_mode == "rr-n2":
                    request_mask = self.nearest_requests(positions, fov)
                elif comm_mode == "none":
                    request_mask = torch.zeros_like(fov)
                else:
                    raise ValueError("comm_mode must be one of " + ", ".join(self.comm_modes) + "; got '"
                                     + comm_mode + "'")
            else:
                if list(request_mask.shape) != list(fov.shape) or request_mask.dtype != torch.bool:
                    raise ValueError("request_mask must be a bool tensor of shape (B, n, n) = "
                                     + str(list(fov.shape)) + ", got " + str(request_mask.dtype) + " "
                                     + str(list(request_mask.shape)))
                if bool((request_mask & ~fov).any()):
                    raise ValueError("request_mask requests an agent outside the requester's field of view "
                                     "(or itself, or a padding agent)")

        e2 = self.communicate(e, positions, request_mask)
        real = agent_mask.reshape(num_flat, 1)
        q = torch.where(real, self.q_values(e2), torch.zeros(1, dtype=dtype, device=e2.device))
        hidden_next = torch.where(real, e2, torch.zeros(1, dtype=dtype, device=e2.device))
        return (q.view(batch, num_agents, self.num_actions), hidden_next.view(batch, num_agents, self.hidden_size),
                request_mask)

    @torch.jit.export
    def forward_sequence(self, obs: Tensor, last_act: Tensor, positions: Tensor, hidden: Tensor,
                         agent_mask: Tensor | None = None, request_masks: Tensor | None = None,
                         comm_mode: str = "dcc") -> tuple[Tensor, Tensor, Tensor]:
        """T consecutive steps of B environments (training: burn-in + learning steps).

        obs (T,B,n,6,9,9), last_act (T,B,n,5), positions (T,B,n,2), hidden (B,n,256) = the stored
        hidden state before step 0, agent_mask (B,n), request_masks (T,B,n,n) (the actor's masks,
        replayed) or None (computed per step by comm_mode). Returns q (T,B,n,5), hidden after every
        step (T,B,n,256) and the masks (T,B,n,n). With given masks the encoder runs once over all
        T*B*n observations.
        """
        if obs.dim() != 6:
            raise ValueError("obs must have shape (T, B, n, 6, 9, 9), got " + str(list(obs.shape)))
        steps = obs.shape[0]
        qs: list[Tensor] = []
        hiddens: list[Tensor] = []
        masks: list[Tensor] = []
        if request_masks is None:
            for t in range(steps):
                q, hidden, mask = self.forward_batch(obs[t], last_act[t], positions[t], hidden, agent_mask,
                                                     None, comm_mode)
                qs.append(q)
                hiddens.append(hidden)
                masks.append(mask)
            return torch.stack(qs), torch.stack(hiddens), torch.stack(masks)
        if request_masks.dim() != 4 or request_masks.shape[0] != steps:
            raise ValueError("request_masks must have shape (T, B, n, n) with T = " + str(steps) + ", got "
                             + str(list(request_masks.shape)))
        batch, num_agents = obs.shape[1], obs.shape[2]
        for t in range(steps):
            self._check_batch(obs[t], last_act[t], positions[t], hidden)
        if agent_mask is None:
            agent_mask = torch.ones((batch, num_agents), dtype=torch.bool, device=obs.device)
        dtype = self.state.weight.dtype
        num_flat = batch * num_agents
        latent = self.encode(obs.reshape(steps * num_flat, self.obs_channels, self.fov_size, self.fov_size).to(dtype),
                             last_act.reshape(steps * num_flat, self.num_actions).to(dtype))
        latent = latent.view(steps, num_flat, -1)
        real = agent_mask.reshape(num_flat, 1)
        zero = torch.zeros(1, dtype=dtype, device=obs.device)
        flat_hidden = hidden.reshape(num_flat, self.hidden_size)
        for t in range(steps):
            fov = self.fov_mask(positions[t], agent_mask)
            if bool((request_masks[t] & ~fov).any()):
                raise ValueError("request_masks[" + str(t) + "] requests an agent outside the requester's "
                                 "field of view (or itself, or a padding agent)")
            e = self.recurrent(latent[t], flat_hidden)
            flat_hidden = torch.where(real, self.communicate(e, positions[t], request_masks[t]), zero)
            qs.append(torch.where(real, self.q_values(flat_hidden), zero).view(batch, num_agents, self.num_actions))
            hiddens.append(flat_hidden.view(batch, num_agents, self.hidden_size))
        return torch.stack(qs), torch.stack(hiddens), request_masks

    @torch.jit.export
    def step(self, obs: Tensor, last_act: Tensor, positions: Tensor, hidden: Tensor,
             comm_mode: str = "dcc") -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """One decision step of one environment (no gradient).

        obs (n,6,9,9), last_act (n,5), positions (n,2) long, hidden (n,256) ->
        actions (n,) long, q (n,5), requests (r,2) long sorted [requester, receiver], hidden_next (n,256).
        """
        with torch.no_grad():
            q, hidden_next, request_mask = self.forward_batch(
                obs.unsqueeze(0), last_act.unsqueeze(0), positions.unsqueeze(0), hidden.unsqueeze(0),
                None, None, comm_mode)
        q = q[0]
        return q.argmax(1), q, torch.nonzero(request_mask[0]), hidden_next[0]

    def forward(self, obs: Tensor, last_act: Tensor, positions: Tensor, hidden: Tensor,
                agent_mask: Tensor | None = None, request_mask: Tensor | None = None,
                comm_mode: str = "dcc") -> tuple[Tensor, Tensor, Tensor]:
        return self.forward_batch(obs, last_act, positions, hidden, agent_mask, request_mask, comm_mode)


def count_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


def make_lively(net: DCCNet, seed: int = 0) -> DCCNet:
    """Deterministically re-initialise ``net`` so that untrained agents move and request each other.

    At PyTorch's default scale the Q values barely depend on the observation, so agents pick the same
    action and masking a neighbour rarely changes it: little is exercised. Here every weight is drawn
    from N(0, gain^2 / fan_in) with gains that keep the encoder's activations from fading (so one
    neighbour's pixel can flip the argmax) and make the recurrent state depend on the input; the
    communication layers and the Q head keep unit gains, since larger ones amplify float32 rounding
    (the batched and per-agent forms must agree to 1e-5 in Q) without making agents any livelier.
    """
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, param in net.named_parameters():
            if name.endswith("bias"):
                param.copy_(torch.randn(param.shape, generator=generator) * 0.1)
            elif param.dim() == 1:  # LayerNorm weight
                param.copy_(1.0 + torch.randn(param.shape, generator=generator) * 0.1)
            else:
                fan_in = param[0].numel()
                gain = _LIVELY_GAINS.get(name.split(".")[0], 1.0)
                param.copy_(torch.randn(param.shape, generator=generator) * (gain / math.sqrt(fan_in)))
    return net


# Per top-level module (found by measuring request counts and action variety on random worlds).
_LIVELY_GAINS = {"obs_encoder": 2.2, "recurrent": 2.0, "comm": 1.0, "adv": 1.0, "state": 1.0}

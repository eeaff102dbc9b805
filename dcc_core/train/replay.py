"""Prioritized sequence replay, n-step targets and the chunking of episodes (shared by every trainer).

An episode is cut into chunks of ``chunk_len`` learnable steps. Each chunk carries its own context: up to
``burn_in`` steps before it (to warm the recurrent state up from the stored hidden state) and ``n_step``
steps after it (for the bootstrap), so a chunk never reads another chunk. Priorities live per learnable
step; a sample is a start step drawn with probability p^alpha / sum p^alpha, and the window it yields is
``burn_in`` context steps, ``learn_len`` learned steps and ``n_step`` bootstrap steps, right-aligned so that
the learned steps sit at the same positions for every item of a batch.

The imitation dataset is the same buffer with alpha = 0 (uniform sampling, FIFO aggregation) and n_step = 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from dcc_core.policy.protocol import HIDDEN_SIZE
from dcc_core.world.grid import NUM_ACTIONS, OBS_SHAPE

OBS_BITS = int(np.prod(OBS_SHAPE))
OBS_BYTES = (OBS_BITS + 7) // 8


def pack_obs(obs: np.ndarray) -> np.ndarray:
    """Bool observations (..., 6, 9, 9) -> packed bits (..., 61) uint8; 8x less replay memory."""
    flat = np.asarray(obs, dtype=bool).reshape(*obs.shape[:-3], OBS_BITS)
    return np.packbits(flat, axis=-1)


def unpack_obs(packed: np.ndarray) -> np.ndarray:
    """Inverse of ``pack_obs``: (..., 61) uint8 -> bool (..., 6, 9, 9)."""
    flat = np.unpackbits(packed, axis=-1, count=OBS_BITS).astype(bool)
    return flat.reshape(*packed.shape[:-1], *OBS_SHAPE)


class SumTree:
    """Array segment tree over non-negative priorities: O(log N) vectorised update and prefix-sum search."""

    def __init__(self, capacity: int) -> None:
        if capacity <= 0:
            raise ValueError(f"SumTree capacity must be positive, got {capacity}")
        self.capacity = capacity
        self.size = 1 << max(0, (capacity - 1).bit_length())
        self.tree = np.zeros(2 * self.size, dtype=np.float64)

    @property
    def total(self) -> float:
        return float(self.tree[1]) if self.size > 1 else float(self.tree[1 if self.size == 1 else 1])

    def values(self, index: np.ndarray) -> np.ndarray:
        return self.tree[np.asarray(index, dtype=np.int64) + self.size]

    def update(self, index: np.ndarray, value: np.ndarray) -> None:
        index = np.asarray(index, dtype=np.int64).ravel()
        value = np.broadcast_to(np.asarray(value, dtype=np.float64), index.shape)
        if index.size == 0:
            return
        if np.any(value < 0) or not np.all(np.isfinite(value)):
            raise ValueError("priorities must be finite and non-negative")
        node = index + self.size
        self.tree[node] = value
        # Recompute parents from their children (not by deltas) so float error never accumulates.
        node = np.unique(node // 2)
        while node.size and node[0] >= 1:
            self.tree[node] = self.tree[2 * node] + self.tree[2 * node + 1]
            if node[0] == 1:
                break
            node = np.unique(node // 2)

    def find(self, prefix: np.ndarray) -> np.ndarray:
        """Leaf index whose cumulative interval contains each prefix sum (in [0, total))."""
        node = np.ones(len(prefix), dtype=np.int64)
        rest = np.asarray(prefix, dtype=np.float64).copy()
        while node[0] < self.size:
            left = 2 * node
            go_right = (rest >= self.tree[left]) & (self.tree[left + 1] > 0)
            rest = np.where(go_right, rest - self.tree[left], rest)
            node = np.where(go_right, left + 1, left)
        return node - self.size


@dataclass
class Chunk:
    """Consecutive steps of one episode: ``prefix`` context steps, then learnable ones, then the suffix.

    Per-step arrays have a leading time axis of ``length`` and an agent axis of ``num_agents``.
    ``hidden[t]`` is the recurrent state the actor fed into step t; ``requests[t, i, j]`` is True when i
    requested j at step t; ``done[t]`` is True when the episode terminated (all on goal) after step t.
    ``labels`` are the expert's actions (-1 where unknown), used by imitation.
    """

    obs: np.ndarray  # (L, n, 61) uint8 packed
    last_act: np.ndarray  # (L, n) int8, -1 before the first step
    positions: np.ndarray  # (L, n, 2) int16
    hidden: np.ndarray  # (L, n, H) float16
    requests: np.ndarray  # (L, n, n) bool
    actions: np.ndarray  # (L, n) int8
    rewards: np.ndarray  # (L, n) float32
    labels: np.ndarray  # (L, n) int8
    done: np.ndarray  # (L,) bool
    learnable: np.ndarray  # (L,) bool
    prefix: int

    @property
    def length(self) -> int:
        return int(self.done.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.actions.shape[1])


class EpisodeRecorder:
    """An actor's local buffer: collects one episode's steps and cuts them into self-contained chunks."""

    def __init__(self, chunk_len: int, burn_in: int, n_step: int) -> None:
        if chunk_len <= 0 or burn_in < 0 or n_step < 0:
            raise ValueError(f"bad chunking chunk_len={chunk_len} burn_in={burn_in} n_step={n_step}")
        self.chunk_len, self.burn_in, self.n_step = chunk_len, burn_in, n_step
        self._steps: list[dict[str, np.ndarray]] = []
        self._offset = 0  # episode index of self._steps[0]
        self._next_start = 0  # episode index of the first step of the next chunk
        self._done = False

    def __len__(self) -> int:
        return self._offset + len(self._steps)

    def add(self, obs: np.ndarray, last_act: np.ndarray, positions: np.ndarray, hidden: np.ndarray,
            requests: np.ndarray, actions: np.ndarray, rewards: np.ndarray, done: bool,
            labels: np.ndarray | None = None) -> list[Chunk]:
        """Record one step (arrays per agent); returns the chunks that became complete."""
        if self._done:
            raise ValueError("EpisodeRecorder.add after the episode terminated; call reset()")
        n = len(actions)
        self._steps.append({
            "obs": pack_obs(obs), "last_act": np.asarray(last_act, dtype=np.int8),
            "positions": np.asarray(positions, dtype=np.int16),
            "hidden": np.asarray(hidden, dtype=np.float16),
            "requests": np.asarray(requests, dtype=bool).reshape(n, n),
            "actions": np.asarray(actions, dtype=np.int8), "rewards": np.asarray(rewards, dtype=np.float32),
            "labels": (np.full(n, -1, np.int8) if labels is None else np.asarray(labels, dtype=np.int8)),
            "done": np.asarray(bool(done)),
        })
        self._done = bool(done)
        out: list[Chunk] = []
        while len(self) >= self._next_start + self.chunk_len + self.n_step:
            out.append(self._cut(self._next_start, self._next_start + self.chunk_len))
            self._next_start += self.chunk_len
            self._trim()
        return out

    def finish(self) -> list[Chunk]:
        """End of the episode (terminated or truncated): the remaining steps as a last chunk."""
        out: list[Chunk] = []
        end = len(self)
        if end > self._next_start:
            chunk = self._cut(self._next_start, end)
            if chunk.learnable.any():
                out.append(chunk)
        self.reset()
        return out

    def reset(self) -> None:
        self._steps, self._offset, self._next_start, self._done = [], 0, 0, False

    def _learnable(self, t: int, end: int) -> bool:
        """Step t has a full n-step target: the episode terminates within n steps, or step t+n exists."""
        if t + self.n_step < end:
            return True
        return any(bool(self._steps[k - self._offset]["done"]) for k in range(t, min(end, t + self.n_step)))

    def _cut(self, start: int, stop: int) -> Chunk:
        end = len(self)
        first = max(self._offset, start - self.burn_in)
        last = min(end, stop + self.n_step)
        rows = self._steps[first - self._offset:last - self._offset]
        fields = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
        learnable = np.array([start <= t < stop and self._learnable(t, end) for t in range(first, last)])
        return Chunk(prefix=start - first, learnable=learnable, **fields)

    def _trim(self) -> None:
        keep_from = max(self._offset, self._next_start - self.burn_in)
        del self._steps[:keep_from - self._offset]
        self._offset = keep_from


@dataclass
class SequenceBatch:
    """A batch of right-aligned windows; window position ``burn_in + j`` is learned step j of an item.

    Agent axes are padded to the batch's largest team (``agent_mask``); window steps that do not exist are
    masked out by ``valid``.
    """

    obs: np.ndarray  # (B, W, n, 6, 9, 9) bool
    last_act: np.ndarray  # (B, W, n) int64, -1 = none
    positions: np.ndarray  # (B, W, n, 2) int64
    requests: np.ndarray  # (B, W, n, n) bool
    actions: np.ndarray  # (B, W, n) int64
    rewards: np.ndarray  # (B, W, n) float32
    labels: np.ndarray  # (B, W, n) int64
    done: np.ndarray  # (B, W) bool
    valid: np.ndarray  # (B, W) bool: the step exists
    learn: np.ndarray  # (B, W) bool: the step is learned
    start: np.ndarray  # (B, W) bool: the window of this item starts here (load hidden0)
    hidden0: np.ndarray  # (B, n, H) float32
    agent_mask: np.ndarray  # (B, n) bool
    weights: np.ndarray  # (B,) float32 importance weights
    index: np.ndarray  # (B, learn_len) int64 priority slots of the learned steps (-1 = none)
    burn_in: int


class PrioritizedSequenceReplay:
    """Fixed-size chunk storage with per-step priorities; the oldest chunk is overwritten first."""

    def __init__(self, capacity: int, chunk_len: int, burn_in: int, n_step: int, max_agents: int,
                 hidden_size: int = HIDDEN_SIZE, alpha: float = 0.6, beta: float = 0.4, priority_eps: float = 1e-6,
                 seed: int = 0) -> None:
        if capacity < chunk_len:
            raise ValueError(f"replay capacity {capacity} is smaller than one chunk ({chunk_len} steps)")
        if not 0.0 <= alpha <= 1.0 or beta < 0.0:
            raise ValueError(f"replay alpha must be in [0, 1] and beta >= 0, got {alpha}, {beta}")
        self.chunk_len, self.burn_in, self.n_step = chunk_len, burn_in, n_step
        self.alpha, self.beta, self.priority_eps = alpha, beta, priority_eps
        self.max_agents, self.hidden_size = max_agents, hidden_size
        self.num_blocks = capacity // chunk_len
        self.block_len = burn_in + chunk_len + n_step
        nb, bl, na = self.num_blocks, self.block_len, max_agents
        self.obs = np.zeros((nb, bl, na, OBS_BYTES), np.uint8)
        self.last_act = np.full((nb, bl, na), -1, np.int8)
        self.positions = np.zeros((nb, bl, na, 2), np.int16)
        self.hidden = np.zeros((nb, bl, na, hidden_size), np.float16)
        self.requests = np.zeros((nb, bl, na, na), bool)
        self.actions = np.zeros((nb, bl, na), np.int8)
        self.rewards = np.zeros((nb, bl, na), np.float32)
        self.labels = np.full((nb, bl, na), -1, np.int8)
        self.done = np.zeros((nb, bl), bool)
        self.learnable = np.zeros((nb, bl), bool)
        self.length = np.zeros(nb, np.int64)
        self.prefix = np.zeros(nb, np.int64)
        self.num_agents = np.zeros(nb, np.int64)
        self.tree = SumTree(nb * chunk_len)
        self.max_priority = 1.0
        self.next_block = 0
        self.chunks_added = 0
        self.steps_added = 0
        self.rng = np.random.default_rng(seed)

    # ---- filling -------------------------------------------------------------------------------
    def __len__(self) -> int:
        """Learnable steps currently stored."""
        return int(np.count_nonzero(self.tree.tree[self.tree.size:self.tree.size + self.tree.capacity]))

    def add(self, chunk: Chunk, priorities: np.ndarray | None = None) -> None:
        """Store a chunk; its learnable steps get ``priorities`` (raw |TD|) or the running maximum."""
        n, length = chunk.num_agents, chunk.length
        if n > self.max_agents:
            raise ValueError(f"chunk has {n} agents, replay holds at most {self.max_agents}")
        if length > self.block_len or chunk.prefix > self.burn_in:
            raise ValueError(f"chunk of length {length} (prefix {chunk.prefix}) does not fit the replay "
                             f"blocks (burn_in {self.burn_in}, chunk_len {self.chunk_len}, n_step {self.n_step})")
        b = self.next_block
        self.last_act[b] = -1
        self.labels[b] = -1
        self.requests[b] = False
        for name in ("obs", "last_act", "positions", "hidden", "actions", "rewards", "labels"):
            getattr(self, name)[b, :length, :n] = getattr(chunk, name)
        self.requests[b, :length, :n, :n] = chunk.requests
        self.done[b] = False
        self.done[b, :length] = chunk.done
        self.learnable[b] = False
        self.learnable[b, :length] = chunk.learnable
        self.length[b], self.prefix[b], self.num_agents[b] = length, chunk.prefix, n
        slots = b * self.chunk_len + np.arange(self.chunk_len)
        learn_pos = chunk.prefix + np.arange(self.chunk_len)
        ok = learn_pos < length
        ok[ok] = chunk.learnable[learn_pos[ok]]
        if priorities is None:
            prio = np.full(self.chunk_len, self.max_priority)
        else:
            prio = np.zeros(self.chunk_len)
            raw = np.asarray(priorities, dtype=np.float64).ravel()
            prio[:raw.size] = raw
            self.max_priority = max(self.max_priority, float(raw.max(initial=0.0)))
        self.tree.update(slots, np.where(ok, (prio + self.priority_eps) ** self.alpha, 0.0))
        self.next_block = (b + 1) % self.num_blocks
        self.chunks_added += 1
        self.steps_added += int(ok.sum())

    def update_priorities(self, index: np.ndarray, td_abs: np.ndarray) -> None:
        """New raw priorities (|TD|) for learned slots; index -1 entries are ignored."""
        index = np.asarray(index, dtype=np.int64).ravel()
        td_abs = np.asarray(td_abs, dtype=np.float64).ravel()
        keep = index >= 0
        index, td_abs = index[keep], td_abs[keep]
        # A slot overwritten since it was sampled now holds another chunk; its value is 0 only if empty.
        alive = self.tree.values(index) > 0
        index, td_abs = index[alive], td_abs[alive]
        if index.size:
            self.max_priority = max(self.max_priority, float(td_abs.max()))
            self.tree.update(index, (td_abs + self.priority_eps) ** self.alpha)

    # ---- sampling ------------------------------------------------------------------------------
    def sample_slots(self, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """Start slots drawn proportionally to stored priority (stratified), and their probabilities."""
        total = self.tree.total
        if total <= 0:
            raise ValueError("cannot sample from an empty replay buffer")
        edges = np.linspace(0.0, total, batch_size + 1)
        prefix = self.rng.uniform(edges[:-1], edges[1:])
        prefix = np.minimum(prefix, np.nextafter(total, 0.0))
        slots = self.tree.find(prefix)
        prob = self.tree.values(slots) / total
        return slots, prob

    def importance_weights(self, prob: np.ndarray) -> np.ndarray:
        """(N P)^-beta normalised by the batch maximum (Schaul et al.)."""
        w = (len(self) * prob) ** (-self.beta)
        return (w / w.max()).astype(np.float32)

    def sample(self, batch_size: int, learn_len: int) -> SequenceBatch:
        slots, prob = self.sample_slots(batch_size)
        return self.gather(slots, learn_len, self.importance_weights(prob))

    def gather(self, slots: np.ndarray, learn_len: int, weights: np.ndarray | None = None) -> SequenceBatch:
        """Windows starting at the given priority slots (burn-in before, learned steps, bootstrap after)."""
        slots = np.asarray(slots, dtype=np.int64)
        bsz = len(slots)
        block, k = slots // self.chunk_len, slots % self.chunk_len
        first_learn = self.prefix[block] + k  # block position of the first learned step
        burn = np.minimum(first_learn, self.burn_in)  # context actually available
        width = self.burn_in + learn_len + self.n_step
        w = np.arange(width)
        block_pos = first_learn[:, None] - self.burn_in + w[None, :]  # (B, W)
        valid = (w[None, :] >= (self.burn_in - burn)[:, None]) & (block_pos < self.length[block][:, None])
        pos = np.clip(block_pos, 0, self.block_len - 1)
        bi = block[:, None]
        learn_w = (w >= self.burn_in) & (w < self.burn_in + learn_len)
        learn = valid & learn_w[None, :] & self.learnable[bi, pos]
        # Learned steps stay inside their own chunk's learnable range; beyond it they are only bootstrap.
        within = (block_pos - self.prefix[block][:, None]) < self.chunk_len
        learn &= within
        n = int(self.num_agents[block].max())
        agent_mask = np.arange(n)[None, :] < self.num_agents[block][:, None]
        v4 = valid[:, :, None]
        obs = unpack_obs(self.obs[bi, pos, :n]) & v4[..., None, None, None]
        start_pos = (self.burn_in - burn)
        start = w[None, :] == start_pos[:, None]
        hidden0 = self.hidden[block, first_learn - burn, :n].astype(np.float32)
        index = slots[:, None] + np.arange(learn_len)[None, :]
        index = np.where(learn[:, self.burn_in:self.burn_in + learn_len], index, -1)
        return SequenceBatch(
            obs=obs,
            last_act=np.where(v4, self.last_act[bi, pos, :n], -1).astype(np.int64),
            positions=self.positions[bi, pos, :n].astype(np.int64),
            requests=self.requests[bi, pos, :n, :n] & v4[..., None],
            actions=self.actions[bi, pos, :n].astype(np.int64),
            rewards=np.where(v4, self.rewards[bi, pos, :n], 0.0).astype(np.float32),
            labels=np.where(v4, self.labels[bi, pos, :n], -1).astype(np.int64),
            done=self.done[bi, pos] & valid,
            valid=valid, learn=learn, start=start, hidden0=hidden0, agent_mask=agent_mask,
            weights=np.ones(bsz, np.float32) if weights is None else np.asarray(weights, np.float32),
            index=index, burn_in=self.burn_in,
        )

    # ---- persistence ---------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        names = ("obs", "last_act", "positions", "hidden", "requests", "actions", "rewards", "labels",
                 "done", "learnable", "length", "prefix", "num_agents")
        state: dict[str, Any] = {k: getattr(self, k) for k in names}
        state.update(tree=self.tree.tree, max_priority=self.max_priority, next_block=self.next_block,
                     chunks_added=self.chunks_added, steps_added=self.steps_added,
                     rng=self.rng.bit_generator.state)
        return state

    def load_state_dict(self, state: dict) -> None:
        for key, value in state.items():
            if key == "tree":
                self.tree.tree[:] = value
            elif key == "rng":
                self.rng.bit_generator.state = value
            elif isinstance(value, np.ndarray):
                getattr(self, key)[...] = value
            else:
                setattr(self, key, value)


def nstep_targets(rewards: torch.Tensor, done: torch.Tensor, next_value: torch.Tensor, gamma: float,
                  n_step: int) -> torch.Tensor:
    """n-step TD targets G_t = sum_{k<n} gamma^k r_{t+k} + gamma^n V(t+n), cut at termination.

    rewards (B, W, A), done (B, W) (terminated after step t), next_value (B, W, A) = max_a Q_target at
    step t. Returns (B, W, A); entries whose window lacks t+n (and did not terminate) are garbage and must
    be masked by the caller (the replay only marks such steps learnable when t+n exists).
    """
    bsz, width = done.shape
    target = torch.zeros_like(rewards)
    alive = torch.ones(bsz, width, 1, dtype=rewards.dtype, device=rewards.device)
    pad_r = torch.cat([rewards, rewards.new_zeros(bsz, n_step, rewards.shape[2])], dim=1)
    pad_d = torch.cat([done, done.new_ones(bsz, n_step)], dim=1).to(rewards.dtype)
    pad_v = torch.cat([next_value, next_value.new_zeros(bsz, n_step, next_value.shape[2])], dim=1)
    for k in range(n_step):
        target = target + alive * (gamma ** k) * pad_r[:, k:k + width]
        alive = alive * (1.0 - pad_d[:, k:k + width, None])
    return target + alive * (gamma ** n_step) * pad_v[:, n_step:n_step + width]


def last_action_onehot(last_act: torch.Tensor) -> torch.Tensor:
    """Index tensor with -1 = none -> float one-hot (..., 5), zeros where none."""
    onehot = torch.nn.functional.one_hot(last_act.clamp(min=0), NUM_ACTIONS).float()
    return onehot * (last_act >= 0).unsqueeze(-1).float()

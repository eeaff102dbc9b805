"""Prioritized sequence replay: proportional sampling, priority updates, importance weights, chunking,
burn-in windows and n-step targets, checked against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dcc_core.train.replay import (
    EpisodeRecorder,
    PrioritizedSequenceReplay,
    SumTree,
    nstep_targets,
    pack_obs,
    unpack_obs,
)

N_AGENTS = 2
HIDDEN = 4


def _record(recorder: EpisodeRecorder, length: int, done_at_end: bool, base: float = 0.0):
    """Feed an episode whose per-step reward encodes the step index (base + t) so slices are traceable."""
    chunks = []
    for t in range(length):
        obs = np.zeros((N_AGENTS, 6, 9, 9), bool)
        obs[0, 1, t % 9, 0] = True
        chunks += recorder.add(
            obs=obs, last_act=np.full(N_AGENTS, t % 5 if t else -1), positions=np.array([[t, 0], [t, 1]]),
            hidden=np.full((N_AGENTS, HIDDEN), float(t)), requests=np.array([[False, t % 2 == 0], [False, False]]),
            actions=np.full(N_AGENTS, t % 5), rewards=np.full(N_AGENTS, base + t, np.float32),
            done=done_at_end and t == length - 1, labels=np.full(N_AGENTS, (t + 1) % 5))
    return chunks + recorder.finish()


def _replay(capacity=64, chunk_len=4, burn_in=2, n_step=2, alpha=0.6, beta=0.4, seed=0):
    return PrioritizedSequenceReplay(capacity=capacity, chunk_len=chunk_len, burn_in=burn_in, n_step=n_step,
                                     max_agents=N_AGENTS, hidden_size=HIDDEN, alpha=alpha, beta=beta, seed=seed)


def test_pack_roundtrip():
    rng = np.random.default_rng(1)
    obs = rng.random((3, 5, 6, 9, 9)) < 0.3
    assert np.array_equal(unpack_obs(pack_obs(obs)), obs)


def test_sumtree_find_matches_cumulative_sum():
    tree = SumTree(7)
    values = np.array([0.5, 0.0, 2.0, 1.0, 0.0, 3.0, 0.25])
    tree.update(np.arange(7), values)
    assert tree.total == pytest.approx(values.sum())
    edges = np.cumsum(values)
    queries = np.linspace(0, values.sum() - 1e-9, 97)
    expected = np.searchsorted(edges, queries, side="right")
    assert np.array_equal(tree.find(queries), expected)
    tree.update([2, 2], [1.0, 5.0])  # duplicates: the last value wins, parents stay consistent
    assert tree.total == pytest.approx(values.sum() - 2.0 + 5.0)


def test_chunking_burn_in_and_suffix():
    rec = EpisodeRecorder(chunk_len=4, burn_in=2, n_step=2)
    chunks = _record(rec, length=10, done_at_end=False)
    # Learnable steps 0-3, 4-7, then 8-9 minus the truncated tail (t+2 missing): none of 8, 9.
    assert len(chunks) == 2
    first, second = chunks
    assert first.prefix == 0 and first.rewards[:, 0].tolist() == [0, 1, 2, 3, 4, 5]
    assert first.learnable.tolist() == [True] * 4 + [False] * 2
    assert second.prefix == 2 and second.rewards[:, 0].tolist() == [2, 3, 4, 5, 6, 7, 8, 9]
    assert second.learnable.tolist() == [False, False, True, True, True, True, False, False]
    assert second.hidden[0, 0, 0] == 2.0  # the stored hidden state of the chunk's first step
    # A terminated episode: its last steps are learnable (no bootstrap needed).
    chunks = _record(EpisodeRecorder(chunk_len=4, burn_in=2, n_step=2), length=6, done_at_end=True)
    assert [c.learnable.sum() for c in chunks] == [4, 2]
    assert chunks[1].done.tolist() == [False, False, False, True]


def test_window_slicing_right_aligned_with_burn_in():
    replay = _replay(chunk_len=4, burn_in=2, n_step=2, alpha=0.0)
    for chunk in _record(EpisodeRecorder(4, 2, 2), length=10, done_at_end=False):
        replay.add(chunk)
    # Slot 4*1 + 1 = second chunk's learnable step k=1, i.e. episode step 5.
    batch = replay.gather(np.array([5, 0]), learn_len=2)
    # Window = 2 burn-in + 2 learned + 2 bootstrap; item 0 holds episode steps 3..8.
    assert batch.rewards[0, :, 0].tolist() == [3, 4, 5, 6, 7, 8]
    assert batch.valid[0].all() and batch.start[0].tolist() == [True] + [False] * 5
    assert batch.hidden0[0, 0, 0] == 3.0
    assert batch.learn[0].tolist() == [False, False, True, True, False, False]
    assert batch.index[0].tolist() == [5, 6]
    # Item 1 starts at the episode's first step: no burn-in available, the window starts two later.
    assert batch.valid[1].tolist() == [False, False, True, True, True, True]
    assert batch.start[1].tolist() == [False, False, True, False, False, False]
    assert batch.rewards[1, 2:, 0].tolist() == [0, 1, 2, 3]
    assert batch.hidden0[1, 0, 0] == 0.0
    assert batch.last_act[1, 2, 0] == -1 and batch.labels[1, 3, 1] == 2
    assert batch.requests[1, 2, 0, 1] and not batch.requests[1, 3, 0, 1]
    assert batch.obs[1, 2, 0, 1, 0, 0] and batch.obs[1, 3, 0, 1, 1, 0]


def test_sampling_follows_priority_power_alpha_and_updates():
    alpha = 0.6
    replay = _replay(capacity=32, chunk_len=4, burn_in=0, n_step=0, alpha=alpha, seed=3)
    for _ in range(4):
        replay.add(_record(EpisodeRecorder(4, 0, 0), length=4, done_at_end=True)[0])
    raw = np.arange(1, 17, dtype=np.float64)
    replay.update_priorities(np.arange(16), raw)
    expected = raw ** alpha / (raw ** alpha).sum()
    counts = np.zeros(16)
    for _ in range(400):
        slots, prob = replay.sample_slots(50)
        np.add.at(counts, slots, 1)
        assert np.allclose(prob, expected[slots])
    freq = counts / counts.sum()
    # 20000 draws: the standard error of each frequency is below 0.0025.
    assert np.abs(freq - expected).max() < 0.01
    # After an update, the new priorities govern the sampling.
    replay.update_priorities(np.array([0]), np.array([1000.0]))
    slots, _ = replay.sample_slots(400)
    share = np.mean(slots == 0)
    new_p0 = 1000.0 ** alpha / (1000.0 ** alpha + (raw[1:] ** alpha).sum())
    assert abs(share - new_p0) < 0.05


def test_importance_weights():
    replay = _replay(capacity=8, chunk_len=4, burn_in=0, n_step=0, alpha=1.0, beta=0.4)
    for _ in range(2):
        replay.add(_record(EpisodeRecorder(4, 0, 0), length=4, done_at_end=True)[0])
    replay.update_priorities(np.arange(8), np.array([1, 1, 1, 1, 2, 2, 2, 2], float) - replay.priority_eps)
    prob = np.array([1 / 12, 2 / 12])
    w = replay.importance_weights(prob)
    expected = (8 * prob) ** -0.4
    assert np.allclose(w, expected / expected.max())
    assert w[1] < w[0] == pytest.approx(1.0)


def test_overwrite_oldest_chunk_and_fifo_priorities():
    replay = _replay(capacity=8, chunk_len=4, burn_in=0, n_step=0, alpha=0.0)
    for base in (0.0, 100.0, 200.0):
        replay.add(_record(EpisodeRecorder(4, 0, 0), length=4, done_at_end=True, base=base)[0])
    assert len(replay) == 8
    batch = replay.gather(np.array([0, 4]), learn_len=1)
    assert batch.rewards[:, 0, 0].tolist() == [200.0, 100.0]


def test_nstep_targets_hand_computed():
    gamma = 0.5
    rewards = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0]]).unsqueeze(-1)
    done = torch.tensor([[False, False, True, False, False]])
    value = torch.tensor([[10.0, 20.0, 30.0, 40.0, 50.0]]).unsqueeze(-1)
    g = nstep_targets(rewards, done, value, gamma, 2)[0, :, 0]
    assert g[0].item() == pytest.approx(1 + 0.5 * 2 + 0.25 * 30)
    assert g[1].item() == pytest.approx(2 + 0.5 * 3)  # terminates after step 2: no bootstrap
    assert g[2].item() == pytest.approx(3.0)
    assert g[3].item() == pytest.approx(4 + 0.5 * 5 + 0.25 * 0)  # window end: caller masks it out
    one = nstep_targets(rewards, done, value, gamma, 1)[0, :, 0]
    assert one[0].item() == pytest.approx(1 + 0.5 * 20) and one[2].item() == pytest.approx(3.0)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="smaller than one chunk"):
        _replay(capacity=2, chunk_len=4)
    replay = _replay()
    with pytest.raises(ValueError, match="empty replay"):
        replay.sample(2, 1)
    with pytest.raises(ValueError, match="non-negative"):
        SumTree(4).update([0], [-1.0])

"""In-process Q-learning fine-tuning: the paper's update runs, priorities and the target follow, and a
checkpoint (with its replay) resumes to the same next update."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dcc_core.data.instances import CurriculumConfig
from dcc_core.train.common import margin_loss, to_tensors, unroll
from dcc_core.train.config import FinetuneConfig, ReplayConfig
from dcc_core.train.finetune import FinetuneTrainer


def _tiny_config() -> FinetuneConfig:
    return FinetuneConfig(num_envs=3, batch_size=4, learn_len=4, learning_starts=32, target_update_interval=3,
                          value_fit_updates=0, heads_only_updates=1,
                          num_threads=1, replay=ReplayConfig(capacity=512, chunk_len=8, burn_in=2, n_step=2,
                                                             max_agents=3),
                          curriculum=CurriculumConfig(start_agents=2, start_size=10, max_agents=3, max_size=15))


def test_updates_move_priorities_and_sync_the_target():
    trainer = FinetuneTrainer(_tiny_config())
    trainer.collect(40)
    assert len(trainer.replay) >= 32
    before = trainer.replay.tree.tree.copy()
    for _ in range(2):
        metrics = trainer.update()
        assert np.isfinite(metrics["loss"]) and metrics["td_abs"] > 0
    assert not np.array_equal(before, trainer.replay.tree.tree)
    net, target = trainer.learner.net.state_dict(), trainer.learner.target.state_dict()
    assert any(not torch.equal(net[k], target[k]) for k in net)  # 2 updates, target refreshed every 3
    trainer.update()
    net, target = trainer.learner.net.state_dict(), trainer.learner.target.state_dict()
    assert all(torch.equal(net[k], target[k]) for k in net)


def test_resume_gives_the_same_next_update(tmp_path):
    config = _tiny_config()
    first = FinetuneTrainer(config)
    first.collect(30)
    first.update()
    torch.save(first.state_dict(with_replay=True), tmp_path / "ckpt.pt")
    first.update()
    resumed = FinetuneTrainer(config)
    resumed.load_state_dict(torch.load(tmp_path / "ckpt.pt", weights_only=False))
    resumed.update()
    for (name, a), b in zip(first.learner.net.state_dict().items(), resumed.learner.net.state_dict().values(),
                            strict=True):
        assert torch.equal(a, b), name
    assert resumed.learner.updates == first.learner.updates == 2


def test_imitation_anchor_adds_the_expert_cross_entropy_to_the_weighted_td_loss():
    config = _tiny_config()
    config.imitation_weight, config.td_weight = 0.5, 0.2
    trainer = FinetuneTrainer(config)
    trainer.collect(40)
    batch = trainer.replay.sample(config.batch_size, config.learn_len)
    assert (batch.labels >= 0).any(), "the collector labels visited states with the expert's actions"
    metrics = trainer.update()
    assert metrics["imitation_loss"] > 0 and np.isfinite(metrics["imitation_loss"])
    assert np.isclose(metrics["loss"], 0.2 * metrics["td_loss"] + 0.5 * metrics["imitation_loss"], rtol=1e-5)
    plain = FinetuneTrainer(_tiny_config())
    plain.collect(10)
    assert not plain.collector.config.label_with_expert  # no anchor, no labelling cost


def test_margin_loss_against_hand_computed_values():
    q = torch.tensor([[[1.0, 0.5, 0.2, 0.0, -1.0],     # expert 0 leads by 0.5 >= margin 0.3: no loss
                       [1.0, 0.9, 0.2, 0.0, -1.0]]])   # expert 1 trails 1.0 by 0.1: 1.0 + 0.3 - 0.9 = 0.4
    labels = torch.tensor([[[0, 1]]]).reshape(1, 2)
    learned = torch.tensor([[True, True]])
    loss, mask = margin_loss(q, labels, learned, 0.3)
    assert mask.tolist() == [[True, True]]
    assert torch.isclose(loss, torch.tensor((0.0 + 0.4) / 2))
    loss, _ = margin_loss(q, torch.tensor([[0, -1]]), learned, 0.6)  # unlabelled entries are left out
    assert torch.isclose(loss, torch.tensor(0.1))  # 0.5 + 0.6 - 1.0


def test_margin_anchor_replaces_the_cross_entropy_and_widens_the_experts_lead():
    config = _tiny_config()
    config.imitation_weight, config.imitation_margin, config.td_weight = 1.0, 0.5, 0.0
    config.heads_only_updates, config.lr = 0, 1e-3
    trainer = FinetuneTrainer(config)
    trainer.collect(40)
    batch = trainer.replay.sample(config.batch_size, config.learn_len)
    tb = to_tensors(batch)
    learned = tb.learn[:, :, None] & tb.agent_mask[:, None, :]
    with torch.no_grad():
        before, _ = margin_loss(unroll(trainer.net, tb), tb.labels, learned, 0.5)
    metrics, _, _ = trainer.learner.update(batch)
    assert np.isclose(metrics["imitation_loss"], float(before), rtol=1e-4)  # the margin loss, not the CE
    for _ in range(20):
        trainer.learner.update(batch)
    with torch.no_grad():
        after, _ = margin_loss(unroll(trainer.net, tb), tb.labels, learned, 0.5)
    assert before > 0 and after < 0.5 * before


def test_large_teams_go_beyond_the_curriculum_without_counting_in_it():
    config = _tiny_config()
    config.large_team_prob, config.large_team_max, config.replay.max_agents = 1.0, 5, 5
    trainer = FinetuneTrainer(config)
    settings_before = list(trainer.curriculum.settings)
    trainer.collect(300)  # past the 256-step limit: every first episode has ended
    teams = {s.world.num_agents for s in trainer.collector.slots}
    assert teams <= {3, 4, 5} and teams & {4, 5}  # beyond the largest unlocked team (2), up to 5
    assert {s.setting[1] for s in trainer.collector.slots} == {10}  # the largest unlocked map
    assert trainer.counters.episodes > 0
    assert trainer.curriculum.settings == settings_before
    assert all(len(h) == 0 for h in trainer.curriculum.history.values())  # nothing reported
    assert np.isfinite(trainer.update()["loss"])
    config.hard_start_prob = 0.25
    assert FinetuneTrainer(config).collector.config.hard_start_prob == 0.25  # restarts of failures, as imitation's
    config.large_team_max = 6  # more agents than the replay holds
    with pytest.raises(ValueError, match="--large-team-max"):
        FinetuneTrainer(config)


def test_finetune_keeps_a_weight_average_that_resumes(tmp_path):
    config = _tiny_config()
    config.ema_decay = 0.9
    trainer = FinetuneTrainer(config)
    trainer.collect(40)
    trainer.update()
    trainer.update()
    key = "adv.weight"
    assert not torch.equal(trainer.ema.weights[key], trainer.net.state_dict()[key])
    torch.save(trainer.state_dict(), tmp_path / "ckpt.pt")
    resumed = FinetuneTrainer(config)
    resumed.load_state_dict(torch.load(tmp_path / "ckpt.pt", weights_only=False))
    assert torch.equal(resumed.ema.weights[key], trainer.ema.weights[key])


def test_run_trains_logs_and_resumes_from_its_checkpoint(tmp_path, capsys):
    """The shared loop (``common.train_loop``) drives fine-tuning: updates only once the replay holds
    ``learning_starts`` steps, a progress line, the checkpoint on exit, and a resume that continues it."""
    from dcc_core.train import finetune

    config = _tiny_config()
    config.total_updates, config.updates_per_collect, config.log_interval_s = 6, 2, 0.0
    first = finetune.run(config, tmp_path / "run")
    assert first.updates == 6 and first.buffer_size() >= config.learning_starts
    assert "updates 6" in capsys.readouterr().out
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert state["updates"] == 6 and state["counters"]["env_steps"] == first.counters.env_steps > 0
    config.total_updates = 10
    resumed = finetune.run(config, tmp_path / "run", resume=tmp_path / "run" / "checkpoint.pt")
    assert resumed.updates == 10 and resumed.counters.env_steps > first.counters.env_steps
    assert resumed.counters.wall_s > first.counters.wall_s


def test_value_fit_moves_only_v_so_the_greedy_policy_stays_and_the_td_error_falls():
    """The value-fit phase trains the state head alone (the dueling argmax ignores it) and its target copy
    follows at once; repeated on one batch, the TD loss falls. The heads-only phase follows, then the rest."""
    config = _tiny_config()
    config.value_fit_updates, config.heads_only_updates, config.value_fit_lr = 100, 1, 1e-2
    trainer = FinetuneTrainer(config)
    trainer.collect(40)
    before = {k: v.clone() for k, v in trainer.net.state_dict().items()}
    batch = trainer.replay.sample(config.batch_size, config.learn_len)
    with torch.no_grad():
        greedy_before = unroll(trainer.net, to_tensors(batch, "cpu")).argmax(-1)
    losses = [trainer.learner.update(batch)[0]["td_loss"] for _ in range(100)]
    after = trainer.net.state_dict()
    changed = {k for k in after if not torch.equal(after[k], before[k])}
    assert changed == {"state.weight", "state.bias"}
    assert torch.equal(trainer.learner.target.state.bias, trainer.net.state.bias)
    with torch.no_grad():
        assert torch.equal(unroll(trainer.net, to_tensors(batch, "cpu")).argmax(-1), greedy_before)
    assert losses[-1] < 0.8 * losses[0]
    trainer.update()  # then the heads alone, the body frozen
    after = trainer.net.state_dict()
    assert {k for k in after if not torch.equal(after[k], before[k])} == {"state.weight", "state.bias",
                                                                           "adv.weight", "adv.bias"}
    trainer.update()  # then the whole network
    after = trainer.net.state_dict()
    assert sum(not torch.equal(after[k], before[k]) for k in after) > 4


def test_the_learner_benchmark_times_an_update_the_learner_really_takes():
    from dcc_core.policy.model import DCCNet
    from dcc_core.train.qlearn import QLearner

    from .conftest import load_script

    bench = load_script("bench_learner")
    batch = bench.synthetic_batch(np.random.default_rng(0), batch=2, agents=3, burn_in=4, request_share=0.5)
    assert batch.requests.any() and batch.learn.sum() == 2  # one learned step per window, some pairs asking
    net = DCCNet()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    metrics, _, td_abs = QLearner(net, 0.99, 2, 2e-4, (), 0.5, 40.0, 1750, learn_agent0_only=True).update(batch)
    assert np.isfinite(metrics["loss"]) and td_abs.shape == (2, 1)
    assert any(not torch.equal(before[k], v) for k, v in net.state_dict().items())

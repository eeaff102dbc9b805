"""The learner's unroll replays the actor's decisions exactly; imitation learns; checkpoints resume exactly;
the curriculum advances from the collector's episodes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dcc_core.data.instances import CurriculumConfig, random_instance
from dcc_core.policy.model import DCCNet, make_lively
from dcc_core.train.common import Collector, CollectorConfig, to_tensors, unroll
from dcc_core.train.config import ImitationConfig
from dcc_core.train.imitation import ImitationTrainer
from dcc_core.train.replay import EpisodeRecorder, PrioritizedSequenceReplay
from dcc_core.world.mapf import MAPFWorld


def _tiny_config(**overrides) -> ImitationConfig:
    config = ImitationConfig(num_envs=4, seq_len=8, burn_in=2, batch_size=4, dataset_capacity=2048,
                             learning_starts=64, collect_steps=8, num_threads=1, beta_decay_updates=10,
                             curriculum=CurriculumConfig(start_agents=2, start_size=10, window=4, pass_rate=0.5))
    for key, value in overrides.items():
        setattr(config, key, value)
    return config


def test_unroll_with_replayed_masks_reproduces_the_actor():
    torch.manual_seed(0)
    net = make_lively(DCCNet(), seed=3).eval()
    rng = np.random.default_rng(5)
    grid, starts, goals = random_instance(rng, 8, 6, density=0.1)
    world = MAPFWorld(grid, starts, goals)
    recorder = EpisodeRecorder(chunk_len=6, burn_in=3, n_step=0)
    replay = PrioritizedSequenceReplay(capacity=24, chunk_len=6, burn_in=3, n_step=0, max_agents=6, alpha=0.0)
    hidden = torch.zeros(6, 256)
    actor_q, num_requests = [], 0
    for _ in range(12):
        obs, onehot = world.observe()
        pos = world.positions.copy()
        with torch.no_grad():
            q, h_next, req = net.forward_batch(torch.from_numpy(obs)[None], torch.from_numpy(onehot)[None],
                                               torch.from_numpy(pos)[None], hidden[None])
        actions = q[0].argmax(-1).numpy()
        last = world.last_actions.copy()
        result = world.step(actions)
        for chunk in recorder.add(obs, last, pos, hidden.numpy(), req[0].numpy(), actions, result.rewards,
                                  result.done):
            replay.add(chunk)
        actor_q.append(q[0])
        num_requests += int(req.sum())
        hidden = h_next[0]
    assert num_requests > 0, "the check needs communication to happen"
    actor_q = torch.stack(actor_q)  # (12, 6, 5)
    # Slot 6 = second chunk's first learned step (episode step 6), burn-in from episode step 3.
    batch = replay.gather(np.array([0, 6]), learn_len=6)
    with torch.no_grad():
        q = unroll(net, to_tensors(batch))
    # fp16 stored hidden states are the only difference.
    scale = actor_q.abs().max()
    assert torch.allclose(q[0, 3:9], actor_q[0:6], atol=1e-5 * scale)
    assert torch.allclose(q[1, 3:9], actor_q[6:12], atol=2e-2 * scale)
    assert (q[1, 3:9].argmax(-1) == actor_q[6:12].argmax(-1)).float().mean() > 0.95


def test_curriculum_advances_from_collected_episodes():
    from dcc_core.data.instances import Curriculum

    curriculum = Curriculum(CurriculumConfig(start_agents=1, start_size=10, window=3, pass_rate=0.9))
    collector = Collector(CollectorConfig(num_envs=3, chunk_len=8, burn_in=0, n_step=0, label_with_expert=True),
                          curriculum, np.random.default_rng(0))
    net = DCCNet().eval()
    episodes = []
    while len(episodes) < 3:
        _, stats = collector.step(net, expert_prob=1.0)  # the expert solves the 1-agent maps
        episodes += stats
    assert all(e.success for e in episodes)
    assert (2, 10) in curriculum.settings and (1, 15) in curriculum.settings


def test_failed_episode_is_restarted_from_before_it_stalled():
    from dcc_core.data.instances import Curriculum

    curriculum = Curriculum(CurriculumConfig(start_agents=3, start_size=10, window=50, pass_rate=0.9))
    config = CollectorConfig(num_envs=1, chunk_len=8, burn_in=0, n_step=0, label_with_expert=True,
                             episode_limit=6, hard_start_prob=1.0, hard_start_rewind=2)
    collector = Collector(config, curriculum, np.random.default_rng(0))
    net = DCCNet().eval()  # PyTorch's default scale: agents barely move, so every 6-step episode fails
    collector.slots.append(collector._new_slot())
    first = collector.slots[0]
    grid, goals = first.world.grid.copy(), first.world.goals.copy()
    stats = []
    while not stats:
        _, stats = collector.step(net)
    assert not stats[0].success and not stats[0].hard_start
    restarted = collector.slots[0]  # the same map and goals, from a configuration the failed episode visited
    assert restarted.hard_start and len(collector.hard_starts) == 1  # kept: drawn again with replacement
    assert np.array_equal(restarted.world.grid, grid) and np.array_equal(restarted.world.goals, goals)
    assert len(first.history) == 7
    assert any(np.array_equal(restarted.world.positions, visited) for visited in first.history)
    while True:
        _, stats = collector.step(net)
        if stats:
            break
    assert stats[0].hard_start and collector.slots[0].hard_start
    assert len(collector.hard_starts) == 2  # a restart that fails again is added again
    assert list(curriculum.history[(3, 10)]) == [False]  # restarts are not draws of the setting

    # The restart point is ``hard_start_rewind`` steps before the last move, not the frozen end state.
    slot = collector.slots[0]
    moves = [slot.world.positions.copy() for _ in range(10)]
    for t in range(1, 6):
        moves[t] = moves[t - 1].copy()
        moves[t][0, 0] += 1 if t % 2 else -1  # agent 0 steps back and forth, then freezes from step 5
    for t in range(6, 10):
        moves[t] = moves[5].copy()
    slot.history = moves
    collector._keep_hard_start(slot)
    assert np.array_equal(collector.hard_starts[-1][2], moves[3])


def test_tiny_imitation_run_loss_falls():
    trainer = ImitationTrainer(_tiny_config())
    trainer.collect(40)
    fixed = trainer.dataset.sample(8, trainer.config.seq_len)
    with torch.no_grad():
        before = float(trainer.loss(fixed)[0])
    for _ in range(25):
        trainer.update()
    with torch.no_grad():
        after, accuracy, _ = trainer.loss(fixed)
    assert float(after) < 0.7 * before
    assert accuracy > 0.5


def test_checkpoint_resume_gives_the_same_next_update(tmp_path):
    config = _tiny_config()
    first = ImitationTrainer(config)
    first.collect(24)
    for _ in range(3):
        first.update()
    torch.save(first.state_dict(with_dataset=True), tmp_path / "ckpt.pt")
    first.update()
    resumed = ImitationTrainer(config)
    resumed.load_state_dict(torch.load(tmp_path / "ckpt.pt", weights_only=False))
    assert resumed.updates == 3
    resumed.update()
    for (name, a), b in zip(first.net.state_dict().items(), resumed.net.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    assert resumed.curriculum.settings == first.curriculum.settings


def test_compact_checkpoint_resumes_with_fresh_optimizer(tmp_path):
    from dcc_core.train.export import compact_checkpoint

    trainer = ImitationTrainer(_tiny_config())
    trainer.collect(16)
    trainer.update()
    trainer.save(tmp_path / "full.pt")
    size = compact_checkpoint(tmp_path / "full.pt", tmp_path / "compact.pt")
    assert size < 10e6
    resumed = ImitationTrainer(_tiny_config())
    resumed.load_state_dict(torch.load(tmp_path / "compact.pt", weights_only=False))
    assert resumed.updates == 1
    assert all(torch.equal(a, b) for a, b in zip(trainer.net.state_dict().values(),
                                                 resumed.net.state_dict().values(), strict=True))
    assert not resumed.optimizer.state  # moments were dropped: Adam restarts
    resumed.collect(16)
    assert np.isfinite(resumed.update()["loss"])


def test_weight_average_and_lr_decay_follow_their_formulas_and_resume(tmp_path):
    import math

    from dcc_core.train.export import net_from_checkpoint

    config = _tiny_config(ema_decay=0.5, lr=1e-3, lr_final=1e-4, lr_decay_updates=4)
    trainer = ImitationTrainer(config)
    trainer.collect(24)
    start = {k: v.clone() for k, v in trainer.net.state_dict().items()}
    trainer.update()
    key = "adv.weight"
    after_one = trainer.net.state_dict()[key]
    # One update with decay 0.5: the average sits half-way between the initial and the trained weights.
    assert torch.allclose(trainer.ema.weights[key], 0.5 * (start[key] + after_one), atol=1e-7)
    assert not torch.equal(trainer.ema.weights[key], after_one)
    assert math.isclose(trainer.current_lr(), 1e-4 + 0.5 * 9e-4 * (1 + math.cos(math.pi / 4)))
    for _ in range(5):
        trainer.update()
    assert math.isclose(trainer.current_lr(), 1e-4)  # decayed to lr_final and held there
    trainer.save(tmp_path / "ckpt.pt")
    resumed = ImitationTrainer(config)
    resumed.load_state_dict(torch.load(tmp_path / "ckpt.pt", weights_only=False))
    assert torch.equal(resumed.ema.weights[key], trainer.ema.weights[key])
    assert math.isclose(resumed.current_lr(), 1e-4)  # same schedule: the decay is not restarted
    averaged = net_from_checkpoint(tmp_path / "ckpt.pt", weights="ema")
    assert torch.equal(averaged.state_dict()[key], trainer.ema.weights[key])


def test_average_of_checkpoints_is_the_mean_of_their_weights(tmp_path):
    from dcc_core.train.cli import main
    from dcc_core.train.export import net_from_checkpoint

    trainer = ImitationTrainer(_tiny_config())
    trainer.save(tmp_path / "a.pt")
    trainer.collect(24)
    trainer.update()
    trainer.save(tmp_path / "b.pt")
    assert main(["average", str(tmp_path / "a.pt"), str(tmp_path / "b.pt"), "--out", str(tmp_path / "avg.pt")]) == 0
    a, b = (torch.load(tmp_path / f, weights_only=False)["model"] for f in ("a.pt", "b.pt"))
    averaged = net_from_checkpoint(tmp_path / "avg.pt").state_dict()
    assert not torch.equal(a["adv.weight"], b["adv.weight"])
    assert all(torch.allclose(averaged[k], (a[k] + b[k]) / 2) for k in a)
    assert main(["average", str(tmp_path / "a.pt"), "--out", str(tmp_path / "x.pt")]) == 2  # one is not an average


@pytest.mark.parametrize("flags, message", [
    ("--hard-start-prob 1.5", "--hard-start-prob must be within [0, 1], got 1.5"),
    ("--curriculum-pass-rate -0.1", "--curriculum-pass-rate must be within [0, 1], got -0.1"),
    ("--temperature 0", "--temperature must be positive, got 0.0"),
    ("--stall-steps -2", "--stall-steps must be >= 0, got -2"),
    ("--lr nan", "--lr must be a finite number, got nan"),
    ("--large-team-prob 0.5 --large-team-max 12", "--large-team-max must exceed --curriculum-max-agents (16), got 12"),
])
def test_out_of_range_training_flag_is_a_one_line_error(tmp_path, capfd, flags, message):
    from dcc_core.train.cli import main

    assert main(["imitation", *flags.split(), "--runs-dir", str(tmp_path / "runs")]) == 2
    assert capfd.readouterr().err == f"dcc-train: error: {message}\n"
    assert not (tmp_path / "runs").exists()  # refused before anything is written


def test_compact_checkpoint_keeps_the_lr_schedule_position(tmp_path):
    from dcc_core.train.export import compact_checkpoint

    config = _tiny_config(lr=1e-3, lr_final=1e-4, lr_decay_updates=10)
    trainer = ImitationTrainer(config)
    trainer.collect(24)
    for _ in range(3):
        trainer.update()
    trainer.lr_start_update = 1  # as if this run had resumed at update 1 with a new schedule
    trainer.save(tmp_path / "full.pt")
    compact_checkpoint(tmp_path / "full.pt", tmp_path / "compact.pt")
    resumed = ImitationTrainer(config)
    resumed.load_state_dict(torch.load(tmp_path / "compact.pt", weights_only=False))
    assert resumed.lr_start_update == 1 and resumed.current_lr() == trainer.current_lr()


def test_an_interrupted_run_keeps_its_work_in_the_checkpoint(tmp_path, monkeypatch):
    from dcc_core.train import imitation

    original = imitation.ImitationTrainer.collect
    calls = [0]

    def collect_then_interrupt(self, steps):  # noqa: ANN001, ANN202
        calls[0] += 1
        if calls[0] == 12:
            raise KeyboardInterrupt  # what Ctrl-C / SIGINT raises in the training loop
        original(self, steps)

    monkeypatch.setattr(imitation.ImitationTrainer, "collect", collect_then_interrupt)
    config = _tiny_config(checkpoint_interval_s=1e9, log_interval_s=1e9)
    with pytest.raises(KeyboardInterrupt):
        imitation.run(config, tmp_path / "run")
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert state["counters"]["updates"] > 0  # no periodic checkpoint was due: the final save kept them


def test_sigterm_stops_a_cli_run_with_its_checkpoint_saved(tmp_path):
    """`kill PID` (and SIGINT, which a shell without job control makes a background job ignore) stops a real
    `dcc-train imitation` process the way Ctrl-C does: exit 130, the checkpoint on disk."""
    import re
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from dcc_core.train.cli import config_flags

    exe = Path(sys.executable).parent / "dcc-train"
    config = _tiny_config(name="t", checkpoint_interval_s=1e9, log_interval_s=0.2)
    cmd = [str(exe), "imitation", *config_flags(config)]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        for line in proc.stdout:  # progress lines: wait until updates have been made
            match = re.search(r"updates (\d+)", line)
            if match and int(match.group(1)) >= 5:
                break
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err
    state = torch.load(tmp_path / "runs" / "t" / "checkpoint.pt", weights_only=False)
    assert state["counters"]["updates"] >= 5


def test_config_flags_give_back_the_config():
    from dcc_core.train.cli import _apply_overrides, build_parser, config_flags

    config = _tiny_config(name="t", priority_alpha=0.5)
    args = build_parser().parse_args(["imitation", *config_flags(config)])
    assert _apply_overrides(ImitationConfig(), args) == config
    assert config_flags(ImitationConfig()) == []


def test_prioritized_dataset_samples_in_proportion_to_the_imitation_loss():
    trainer = ImitationTrainer(_tiny_config(priority_alpha=1.0))
    trainer.collect(24)
    tree = trainer.dataset.tree
    stored = tree.values(np.arange(tree.capacity))
    assert np.allclose(stored[stored > 0], 1.0 + 1e-6)  # new chunks: the running maximum (1 at first)
    batch = trainer.dataset.sample(4, trainer.config.seq_len)
    trainer.dataset.sample = lambda *_: batch  # the update learns from this batch
    with torch.no_grad():
        _, _, expected = trainer.loss(batch)  # the priorities come from the loss before the step
    trainer.update()
    learned = batch.index >= 0
    assert learned.sum() > 4 and expected[learned].std() > 0
    np.testing.assert_allclose(tree.values(batch.index[learned]), expected[learned] + 1e-6, rtol=1e-5)
    # Sampling follows the new priorities: a slot now holds (its loss) / (sum of all) of the mass.
    slots, prob = trainer.dataset.sample_slots(8)
    np.testing.assert_allclose(prob, tree.values(slots) / tree.total)


def test_imitation_labels_large_teams_beyond_the_curriculum_and_learns_from_them():
    config = _tiny_config(large_team_prob=1.0, large_team_max=5)
    config.curriculum.max_agents = 2
    trainer = ImitationTrainer(config)
    assert trainer.dataset.max_agents == 5  # sized for the large teams, not the curriculum's 2
    settings_before = list(trainer.curriculum.settings)
    trainer.collect(300)  # past the 256-step limit: every first episode has ended
    teams = {s.world.num_agents for s in trainer.collector.slots}
    assert teams <= {3, 4, 5} and teams & {4, 5}  # beyond the largest unlocked team (2), up to 5
    assert trainer.counters.episodes > 0 and trainer.curriculum.settings == settings_before
    batch = trainer.dataset.sample(config.batch_size, config.seq_len)
    assert batch.agent_mask.sum(-1).min() >= 3  # only large teams were drawn: their labelled steps are learned
    assert np.isfinite(trainer.update()["loss"])
    with pytest.raises(ValueError, match="--large-team-max must exceed --curriculum-max-agents"):
        ImitationTrainer(_tiny_config(large_team_prob=0.5, large_team_max=16))  # not beyond the curriculum's 16

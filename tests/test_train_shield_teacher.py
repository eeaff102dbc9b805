"""The shield teacher labels what CS-PIBT would execute over the learner's Q values; batches keep the PIBT stream's
share; the guard rolls back after two significant drops and keeps its history across a resume; bad flags are
refused in one line."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from dcc_core.data.instances import CurriculumConfig
from dcc_core.planning.shield import CSPIBTShield
from dcc_core.policy.model import DCCNet, make_lively
from dcc_core.train.cli import main
from dcc_core.train.common import load_checkpoint
from dcc_core.train.config import GuardConfig, ImitationConfig, ShieldTeacherConfig
from dcc_core.train.guard import Guard, off_goal, score, standard_error
from dcc_core.train.imitation import scheduled_lr
from dcc_core.train.shield_teacher import ShieldLabeler, ShieldTeacherTrainer, run
from dcc_core.world.grid import STAY
from dcc_core.world.mapf import MAPFWorld

VAL_8 = "data/validation/40length_8agents_0.3density.pth.gz"


def _corridor() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 3x7 room: two agents head-on in the middle row, each with its goal behind the other."""
    grid = np.zeros((3, 7), np.int64)
    starts = np.array([[1, 1], [1, 5]])
    goals = np.array([[1, 5], [1, 1]])
    return grid, starts, goals


def test_labels_are_the_shields_actions_over_the_learners_q_and_skip_agents_on_goal():
    grid, starts, goals = _corridor()
    settings = ShieldTeacherConfig(rescue_after=0)
    labeler = ShieldLabeler(grid, goals, None, settings)
    shield = CSPIBTShield(grid, goals, stall_steps=settings.stall_steps)
    world = MAPFWorld(grid, starts, goals)
    rng = np.random.default_rng(0)
    q_right_left = np.zeros((2, 5))
    q_right_left[0, 3], q_right_left[1, 2] = 1.0, 1.0  # both want to walk straight at each other
    for _ in range(6):
        q = q_right_left + 0.01 * rng.random((2, 5))
        labels, executed = labeler(world.positions, q), shield(world.positions, q)
        away = (world.positions != goals).any(axis=1)
        assert np.array_equal(labels[away], executed[away])  # no rescue: CS-PIBT itself
        assert (labels[~away] == -1).all()  # agents on their goals get no label
        assert not world.step(executed).collided.any()  # a conflict-free joint move
    assert labeler.disagreed > 0  # the shield made someone yield where the greedy actions collide
    # An agent on its goal gets no label; the off-goal one does.
    labeler = ShieldLabeler(grid, goals, None, settings)
    on_goal = np.array([[1, 5], [0, 0]])
    labels = labeler(on_goal, np.zeros((2, 5)))
    assert labels[0] == -1 and labels[1] >= 0


def test_a_stuck_learner_gets_the_rescue_plan_for_the_whole_window():
    grid, starts, goals = _corridor()
    settings = ShieldTeacherConfig(stall_steps=0, rescue_after=4, rescue_steps=3)
    labeler = ShieldLabeler(grid, goals, None, settings)
    q = np.zeros((2, 5))
    q[:, STAY] = 1.0  # the learner stays put: the shield keeps its stay until a rescue
    labels = [labeler(starts, q) for _ in range(8)]
    # The shield alone would label one step of the deadlock from its plan; the teacher labels every step of the
    # rescue window from a plan made where the learner actually stands.
    assert labeler.rescue_labels == settings.rescue_steps
    assert labeler.replans == settings.rescue_steps - 1
    assert sum(bool((lab != STAY).any()) for lab in labels) >= settings.rescue_steps


def _config(tmp_val: bool = True, **overrides) -> ImitationConfig:
    config = ImitationConfig(
        teacher="shield", num_envs=2, seq_len=6, burn_in=2, batch_size=4, dataset_capacity=256, learning_starts=24,
        collect_steps=6, updates_per_collect=2, num_threads=1, beta_start=0.0, beta_end=0.0, lr=1e-5,
        lr_warmup_updates=3, total_updates=4, log_interval_s=1e9, checkpoint_interval_s=1e9, premessage_weight=0.1,
        crowd_prob=0.5, crowd_min_size=8, crowd_max_size=9, crowd_min_agents=4, crowd_max_agents=8,
        shield=ShieldTeacherConfig(dataset_capacity=256, rescue_after=6, rescue_steps=3),
        guard=GuardConfig(val_every=2 if tmp_val else 0, val_sets=f"{VAL_8}:2", val_cases=50, probe_windows=2,
                          probe_every=1),
        curriculum=CurriculumConfig(start_agents=2, start_size=10, window=4))
    for key, value in overrides.items():
        setattr(config, key, value)
    return config


def test_each_batch_keeps_the_pibt_share():
    for share, batch, expect in ((0.7, 8, (6, 2)), (0.7, 10, (7, 3)), (1.0, 4, (4, 0)), (0.75, 4, (3, 1))):
        config = _config(False, batch_size=batch)
        config.shield.pibt_share = share
        pibt, shield = ShieldTeacherTrainer(config).split()
        assert (pibt, shield) == expect and pibt / batch >= share


def test_warm_up_then_decay():
    config = _config(lr=1e-5, lr_warmup_updates=10, lr_final=1e-6, lr_decay_updates=100)
    assert scheduled_lr(config, 0) == pytest.approx(1e-6)
    assert scheduled_lr(config, 5) == pytest.approx(5.5e-6)
    assert scheduled_lr(config, 10) == pytest.approx(1e-5)
    assert scheduled_lr(config, 60) == pytest.approx(5.5e-6)
    assert scheduled_lr(config, 500) == pytest.approx(1e-6)


class _Scripted:
    """Validation results read from a list, one per call (the guard's evaluator is any such function)."""

    def __init__(self, successes: list[float], cases: int = 100) -> None:
        self.successes, self.cases = list(successes), cases

    def __call__(self, net: DCCNet) -> dict[str, dict[str, float]]:
        s = self.successes.pop(0)
        return {"v.pth.gz": {"success": s, "avg_steps": 0.0, "avg_comm": 0.0, "cases": self.cases}}


def test_guard_rolls_back_after_two_significant_drops_and_halves_the_rate():
    torch.manual_seed(0)
    net = make_lively(DCCNet(), seed=1)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-5)
    # 0.80 best; 0.76 is within two standard errors (no count); 0.60 twice in a row rolls back; then 0.62 once.
    guard = Guard(GuardConfig(val_every=1), _Scripted([0.8, 0.76, 0.6, 0.6, 0.62]))
    best = {k: v.clone() for k, v in net.state_dict().items()}
    events = []
    for u in range(5):
        events.append(guard.validate(u, net, optimizer, 1e-5)["event"])
        with torch.no_grad():
            net.adv.bias.add_(1.0)  # training moves the weights between validations
    assert events == ["best", "validated", "validated", "rollback to 0", "validated"]
    assert guard.lr_scale == 0.5 and guard.rollbacks == 1 and guard.drops == 1
    se = math.hypot(math.sqrt(0.8 * 0.2 / 100), math.sqrt(0.76 * 0.24 / 100))
    assert 0.04 < 2 * se  # why 0.76 did not count
    net_after_rollback = guard.best_state["model"]
    assert all(torch.equal(net_after_rollback[k], best[k]) for k in best)
    results = {"a": {"success": 0.5, "cases": 100}, "b": {"success": 1.0, "cases": 100}}
    assert score(results) == pytest.approx(0.75) and standard_error(results) == pytest.approx(0.025)


def test_a_score_over_other_validation_cases_starts_a_new_best_instead_of_counting_a_drop():
    net = make_lively(DCCNet(), seed=1)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-5)
    guard = Guard(GuardConfig(val_every=1), _Scripted([0.9, 0.6, 0.6, 0.6]))
    assert guard.validate(0, net, optimizer, 1e-5)["event"] == "best"
    guard.evaluator = _Scripted([0.6, 0.6, 0.55], cases=50)  # resumed with a smaller subset
    events = [guard.validate(u, net, optimizer, 1e-5)["event"] for u in (1, 2, 3)]
    assert events == ["best", "validated", "validated"] and guard.rollbacks == 0
    assert guard.best["updates"] == 1 and guard.best["cases"] == {"v.pth.gz": 50}


def test_off_goal_reads_the_heuristic_at_the_agents_cell():
    grid = np.zeros((5, 5), np.int64)
    world = MAPFWorld(grid, np.array([[2, 2], [0, 0]]), np.array([[2, 2], [4, 4]]))
    obs, _ = world.observe()
    assert off_goal(torch.from_numpy(obs)).tolist() == [False, True]


def test_a_short_run_validates_probes_and_resumes_with_its_history(tmp_path: Path):
    config = _config()
    trainer = run(config, tmp_path, init_from=Path("models/train_checkpoint.pt"))
    assert trainer.updates == 4
    history = [r["updates"] for r in trainer.guard.history]
    assert history == [0, 2]  # at the start, then every val_every updates
    assert trainer.guard.history[0]["sets"]["40length_8agents_0.3density.pth.gz"]["cases"] == 2  # FILE:N
    assert trainer.guard.probes and 0.0 <= trainer.guard.last_flip <= 1.0
    assert trainer.shield_counts["labelled"] > 0
    assert (tmp_path / "ckpt_00002.pt").is_file() and (tmp_path / "compact.pt").is_file()
    state = load_checkpoint(tmp_path / "compact.pt")
    assert "optimizer" not in state and state["guard"]["history"][0]["updates"] == 0
    config.total_updates = 6
    resumed = run(config, tmp_path, resume=tmp_path / "checkpoint.pt")
    assert resumed.updates == 6
    assert [r["updates"] for r in resumed.guard.history] == [0, 2, 4]
    # The probe is the start's: a resumed run measures flips against the same states and actions.
    assert torch.equal(resumed.guard.probe_start[0], trainer.guard.probe_start[0])


def test_the_margin_loss_leaves_actions_the_learner_already_takes_alone(tmp_path: Path):
    """With labels the learner already takes, DQfD's margin loss is zero and moves no weight, where the
    cross-entropy at T=0.1 still pushes (it widens the gaps the Q-learning stage set)."""
    from dcc_core.train.common import to_tensors, unroll
    from dcc_core.train.shield_teacher import _loss

    trainer = run(_config(False, total_updates=2), tmp_path, init_from=Path("models/train_checkpoint.pt"))
    net = trainer.net
    net.train()
    batch = trainer.dataset.sample(4, trainer.config.seq_len)
    with torch.no_grad():
        greedy = unroll(net, to_tensors(batch)).argmax(-1).numpy()
    batch.labels = np.where(batch.labels >= 0, greedy, batch.labels)

    def grad_norm(margin: float) -> tuple[float, float]:
        net.zero_grad(set_to_none=False)
        loss, _ = _loss(net, batch, 0.1, 0.0, margin)
        loss.backward()
        return loss.item(), math.sqrt(sum(float((p.grad ** 2).sum()) for p in net.parameters() if p.grad is not None))

    margin_value, margin_grad = grad_norm(1e-6)
    ce_value, ce_grad = grad_norm(0.0)
    assert margin_value == 0.0 and margin_grad == 0.0
    assert ce_value > 0.0 and ce_grad > 0.0


@pytest.mark.parametrize("flags, message", [
    (["--guard-val-every", "10", "--guard-val-sets", "data/testsets/40length_32agents_0.3density.pth.gz"],
     "--guard-val-sets must name files under data/validation"),
    (["--shield-pibt-share", "1.5"], "--shield-pibt-share must be within [0, 1], got 1.5"),
    (["--crowd-prob", "0.5", "--crowd-max-agents", "200"], "--crowd-max-agents must leave half"),
    (["--crowd-prob", "0.5", "--crowd-min-size", "30", "--crowd-max-size", "20"],
     "--crowd-max-size must be >= --crowd-min-size (30), got 20"),
    (["--guard-lr-cut", "2"], "--guard-lr-cut must be within [0, 1], got 2.0"),
    (["--guard-val-every", "10", "--guard-val-sets", f"{VAL_8}:ten"], "must give FILE or FILE:N with a whole N"),
])
def test_bad_values_are_refused_in_one_line(flags, message, tmp_path, capfd):
    assert main(["imitation", "--runs-dir", str(tmp_path), "--teacher", "shield", *flags]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not any(tmp_path.iterdir())

"""Stage 1 with the shielded system as the teacher (``dcc-train imitation --teacher shield``).

The learner runs unshielded on its own states, so that its failures happen; at every step each off-goal agent is
labelled with the action the central CS-PIBT shield (``dcc_core.planning.shield.CSPIBTShield``, the one
``dcc-eval --shield cs-pibt`` runs) would execute there over the learner's own Q values: its stall rule included,
and the expert's rescue plan where a rescue would run. The labels stay close to the learner (the shield keeps an
agent's top choice wherever it conflicts with nobody) and consistent from step to step (one shield follows the
whole rollout, with its running priorities).

While the shield's rescue would be running (``rescue_steps`` steps after it starts) but the learner has left the
plan, the label comes from a fresh plan from the learner's own configuration (same planner and budget): the shield
itself would drop a plan the agents left and wait another ``rescue_after`` steps, which labels only one step of a
deadlock with the planner's way out.

These labels are aggregated with the one-step PIBT stream the shipped weights came from: two datasets, and each
batch draws ``pibt_share`` of its sequences from the PIBT one (per-source sampling), so the original data stays the
majority. The loop is the guarded one (``dcc_core.train.guard``): warm-up then decay of the rate, off-goal
accuracy, a probe of flipped actions, and validation with rollback.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dcc_core.planning.expert import SolverConfig, plan_actions, solve
from dcc_core.planning.shield import CSPIBTShield
from dcc_core.train.common import (
    Collector,
    TensorBatch,
    _EnvSlot,
    imitation_loss,
    load_checkpoint,
    margin_loss,
    save_atomic,
    to_tensors,
    train_loop,
    unroll,
)
from dcc_core.train.config import ImitationConfig, ShieldTeacherConfig
from dcc_core.train.export import COMPACT_KEYS
from dcc_core.train.guard import Guard, accuracies, summary, validation_evaluator
from dcc_core.train.imitation import ImitationTrainer, collector_config, max_team, start_from
from dcc_core.train.replay import PrioritizedSequenceReplay, SequenceBatch


class ShieldLabeler:
    """Labels along one unshielded rollout: what the shield would execute at each of the learner's states."""

    def __init__(self, grid: np.ndarray, goals: np.ndarray, dist: np.ndarray | None,
                 settings: ShieldTeacherConfig) -> None:
        self.settings = settings
        self.shield = CSPIBTShield(grid, goals, dist, stall_steps=settings.stall_steps,
                                   rescue_after=settings.rescue_after, rescue_steps=settings.rescue_steps,
                                   rescue_iterations=settings.rescue_iterations)
        self.goals = np.asarray(goals, dtype=np.int64)
        self.window = 0  # steps left of a rescue the shield would be running
        self._plan: np.ndarray | None = None  # this labeler's own plan from the learner's configuration
        self._plan_actions: np.ndarray | None = None
        self._offset = 0
        self.labelled = 0  # labelled (agent, step) entries
        self.disagreed = 0  # of those, where the label is not the learner's greedy action
        self.rescue_labels = 0  # steps labelled from a rescue plan
        self.replans = 0  # plans made because the learner left a rescue plan

    def __call__(self, positions: np.ndarray, q: np.ndarray) -> np.ndarray:
        positions = np.asarray(positions, dtype=np.int64)
        q = np.asarray(q, dtype=np.float64)
        greedy = q.argmax(-1)
        rescues, rescued = self.shield.rescues, self.shield.rescued_steps
        actions = self.shield(positions, q, proposed=greedy)
        if self.shield.rescues > rescues:  # a rescue starts here: its plan's first step
            self.window, self._plan = self.settings.rescue_steps - 1, None
            self.rescue_labels += 1
        elif self.shield.rescued_steps > rescued:  # the learner is on the shield's own plan
            self.window = max(0, self.window - 1)
            self.rescue_labels += 1
        elif self.window > 0:
            self.window -= 1
            planned = self._planned(positions)
            if planned is not None:
                actions = planned
                self.rescue_labels += 1
        label = self.settings.label_on_goal | (positions != self.goals).any(axis=1)
        labels = np.where(label, actions, -1).astype(np.int64)
        self.labelled += int(label.sum())
        self.disagreed += int((label & (actions != greedy)).sum())
        return labels

    def _planned(self, positions: np.ndarray) -> np.ndarray | None:
        """The next step of a plan from ``positions`` (the current one while the learner follows it)."""
        on_plan = (self._plan is not None and self._offset < len(self._plan_actions)
                   and np.array_equal(self._plan[self._offset], positions))
        if not on_plan:
            plan = solve(self.shield.grid, positions, self.goals, max_steps=512, time_limit_s=float("inf"),
                         config=SolverConfig(max_iterations=self.settings.rescue_iterations))
            self.replans += 1
            if plan is None or len(plan) < 2:
                self._plan = None
                return None
            self._plan, self._plan_actions, self._offset = plan, plan_actions(plan), 0
        actions = self._plan_actions[self._offset]
        self._offset += 1
        return actions.copy()


@dataclass
class ShieldCollector(Collector):
    """A collector whose episodes are labelled by ``ShieldLabeler`` over the learner's Q values of each step."""

    settings: ShieldTeacherConfig = field(default_factory=ShieldTeacherConfig)
    labelled: int = 0
    disagreed: int = 0
    rescue_labels: int = 0

    def _slot(self, *args: Any, **kwargs: Any) -> _EnvSlot:
        slot = super()._slot(*args, **kwargs)
        world = slot.world
        slot.labeler = ShieldLabeler(world.grid, world.goals, world.goal_distances, self.settings)  # type: ignore
        return slot

    def _label(self, s: _EnvSlot, b: int, q: torch.Tensor) -> np.ndarray | None:
        labeler = s.labeler
        assert isinstance(labeler, ShieldLabeler)
        before = labeler.labelled, labeler.disagreed, labeler.rescue_labels
        labels = labeler(s.world.positions, q[b, :s.world.num_agents].numpy())
        self.labelled += labeler.labelled - before[0]
        self.disagreed += labeler.disagreed - before[1]
        self.rescue_labels += labeler.rescue_labels - before[2]
        return labels


def _loss(net: torch.nn.Module, batch: SequenceBatch, temperature: float, premessage_weight: float,
          margin: float = 0.0) -> tuple[torch.Tensor, dict[str, float]]:
    """Cross-entropy on Q / temperature, or with ``margin`` > 0 DQfD's large-margin loss (zero where the label
    already leads by the margin: it moves only the actions it disagrees with, and leaves the Q gaps the
    Q-learning stage shaped elsewhere), plus the pre-message term, over one stream's batch; and its accuracies."""
    tb: TensorBatch = to_tensors(batch)
    learned = tb.learn[:, :, None] & tb.agent_mask[:, None, :]
    if premessage_weight > 0:
        q, q_pre = unroll(net, tb, premessage=True)
    else:
        q, q_pre = unroll(net, tb), None

    def imitate(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if margin > 0:
            return margin_loss(values, tb.labels, learned, margin)
        return imitation_loss(values, tb.labels, learned, temperature)

    loss, _ = imitate(q)
    stats = accuracies(q.detach(), tb)
    if q_pre is not None:
        pre_loss, mask = imitate(q_pre)
        loss = loss + premessage_weight * pre_loss
        stats["premessage_accuracy"] = float((q_pre.detach()[mask].argmax(-1) == tb.labels[mask]).float().mean())
    return loss, stats


class ShieldTeacherTrainer(ImitationTrainer):
    """``ImitationTrainer`` with a second, shield-labelled stream and the guarded loop."""

    tag = "shield_teacher"

    def __init__(self, config: ImitationConfig, save_dataset: bool = False, run_dir: Path | None = None,
                 evaluator: Any = None) -> None:
        super().__init__(config, save_dataset)
        s = config.shield
        self.shield_dataset = PrioritizedSequenceReplay(
            capacity=s.dataset_capacity, chunk_len=config.seq_len, burn_in=config.burn_in, n_step=0,
            max_agents=max_team(config), alpha=0.0, beta=0.0, seed=config.seed + 1)
        stream = collector_config(config, "shield")
        stream.hard_start_prob = 0.0  # the learner's own states, failures included, are the point: no restarts
        self.shield_collector = ShieldCollector(stream, self.curriculum, self.rng, settings=s)
        self.run_dir = run_dir
        if evaluator is None and config.guard.val_every > 0:
            evaluator = validation_evaluator(config.guard, config.comm_mode)
        self.guard = Guard(config.guard, evaluator, run_dir)
        self.shield_counts = {"labelled": 0, "disagreed": 0, "rescue_labels": 0}

    # ---- collection ---------------------------------------------------------------------------
    def collect(self, steps: int) -> None:
        super().collect(steps)
        self.net.eval()
        c = self.shield_collector
        for _ in range(steps):
            chunks, stats = c.step(self.net)
            for chunk in chunks:
                self.shield_dataset.add(chunk)
            self.recent += self.counters.count(self.config.num_envs, stats)
        for key in self.shield_counts:
            self.shield_counts[key] += getattr(c, key)
            setattr(c, key, 0)

    def buffer_size(self) -> int:
        # Updates wait for both streams, so that no batch is all of one stream by accident.
        return min(len(self.dataset), len(self.shield_dataset) * 2)

    # ---- updates -----------------------------------------------------------------------------
    def split(self) -> tuple[int, int]:
        """Sequences per batch from the PIBT stream and from the shield stream (at least ``pibt_share`` PIBT)."""
        b = self.config.batch_size
        pibt = min(b, math.ceil(self.config.shield.pibt_share * b - 1e-9))
        return pibt, b - pibt

    def current_lr(self) -> float:
        return super().current_lr() * self.guard.lr_scale

    def update(self) -> dict[str, float]:
        if self.guard.due(self.updates) and self.guard.evaluator is not None:
            self.validate()
        if not self.guard.probes and self.config.guard.probe_windows > 0:
            k = self.config.guard.probe_windows
            self.guard.set_probes(self.net, [self.dataset.sample(k, self.config.seq_len),
                                             self.shield_dataset.sample(k, self.config.seq_len)])
        self.net.train()
        c = self.config
        n_pibt, n_shield = self.split()
        parts = [("pibt", self.dataset, n_pibt), ("shield", self.shield_dataset, n_shield)]
        total = torch.zeros(())
        metrics: dict[str, float] = {}
        for name, dataset, count in parts:
            if count == 0:
                continue
            loss, stats = _loss(self.net, dataset.sample(count, c.seq_len), c.temperature, c.premessage_weight,
                                c.shield.margin)
            total = total + loss * (count / c.batch_size)  # each stream weighs as its share of the batch
            metrics[f"loss_{name}"] = float(loss.detach())
            metrics.update({f"{k}_{name}": v for k, v in stats.items()})
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.net.parameters(), c.grad_clip)
        lr = self.current_lr()
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.step()
        self.updates += 1
        if self.ema is not None:
            self.ema.update(self.net)
        metrics.update(loss=float(total.detach()), grad_norm=float(grad_norm), lr=lr, beta=self.expert_prob(),
                       accuracy=metrics.get("accuracy_pibt", float("nan")))
        counts = self.shield_counts
        metrics["shield_disagreement"] = counts["disagreed"] / max(1, counts["labelled"])
        if self.guard.probes and self.updates % max(1, self.config.guard.probe_every) == 0:
            metrics["probe_flip_share"] = self.guard.flip_share(self.net)
        self.guard.scalars(self.updates, {"guard/lr": lr})
        return metrics

    def validate(self) -> dict[str, Any]:
        """Validate now (guard), print the line, and checkpoint: a resumed run keeps the record."""
        started = time.monotonic()
        record = self.guard.validate(self.updates, self.net, self.optimizer, self.current_lr())
        print(f"{time.strftime('%H:%M:%S')} {summary(record)} in {time.monotonic() - started:.0f} s", flush=True)
        if self.run_dir is not None:
            self.save(self.run_dir / "checkpoint.pt")
            self.save_compact(self.run_dir / f"ckpt_{self.updates:05d}.pt")
        return record

    def progress(self, metrics: dict[str, float]) -> str:
        counts = self.shield_counts
        return (f"acc pibt {metrics.get('accuracy_pibt', float('nan')):.3f} "
                f"(off goal {metrics.get('accuracy_off_goal_pibt', float('nan')):.3f}) "
                f"shield {metrics.get('accuracy_shield', float('nan')):.3f} "
                f"(off goal {metrics.get('accuracy_off_goal_shield', float('nan')):.3f}) "
                f"lr {metrics.get('lr', 0.0):.2e} flips {self.guard.last_flip:.3f} "
                f"shield changes {counts['disagreed'] / max(1, counts['labelled']):.3f} of "
                f"{counts['labelled']} labels ({counts['rescue_labels']} rescue) "
                f"shield buffer {len(self.shield_dataset)} rollbacks {self.guard.rollbacks}")

    # ---- checkpoints ----------------------------------------------------------------------------
    def state_dict(self, with_dataset: bool = False) -> dict[str, Any]:
        state = super().state_dict(with_dataset)
        state["guard"] = self.guard.state_dict()
        state["shield_counts"] = dict(self.shield_counts)
        if with_dataset:
            state["shield_dataset"] = self.shield_dataset.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.shield_collector.curriculum = self.curriculum
        self.shield_collector.slots.clear()
        if "guard" in state:
            self.guard.load_state_dict(state["guard"])
            if self.guard.best is not None and self.guard.best_state is None:  # a compact file at its best
                self.guard.best_state = {"model": copy.deepcopy(self.net.state_dict())}
        self.shield_counts.update(state.get("shield_counts", {}))
        if "shield_dataset" in state:
            self.shield_dataset.load_state_dict(state["shield_dataset"])

    def save_compact(self, path: Path) -> int:
        """The small resumable form: weights, config, curriculum, counters and the guard's history, best weights
        and probe (no optimizer moments, no datasets); ``--resume`` continues from it with a fresh Adam."""
        state = self.state_dict()
        compact = {k: state[k] for k in COMPACT_KEYS if k in state}
        compact["guard"] = self.guard.state_dict(with_optimizer=False)
        if self.guard.best is not None and self.guard.best["updates"] == self.updates:
            compact["guard"]["best_state"] = None  # the same weights as "model": stored once
        compact["shield_counts"] = state["shield_counts"]
        compact["compact"] = True
        save_atomic(compact, path)
        return path.stat().st_size


def run(config: ImitationConfig, run_dir: Path, resume: Path | None = None, init_from: Path | None = None,
        save_dataset: bool = False) -> ShieldTeacherTrainer:
    """Train with the shield teacher (``common.train_loop``), checkpointing to ``run_dir``; resumable."""
    run_dir = Path(run_dir)
    trainer = ShieldTeacherTrainer(config, save_dataset, run_dir)
    if resume is not None:
        trainer.load_state_dict(load_checkpoint(resume))
    elif init_from is not None and start_from(trainer, init_from, config):
        trainer.shield_collector.curriculum = trainer.curriculum
    try:
        train_loop(trainer, config, run_dir)
    finally:
        trainer.save_compact(run_dir / "compact.pt")
        trainer.guard.close()
    return trainer


__all__ = ["ShieldCollector", "ShieldLabeler", "ShieldTeacherTrainer", "run"]

"""Stage 1 of the local recipe: DAgger imitation through the whole DCC network.

Read top to bottom: roll out the learner (the expert's joint action replaces it with a probability beta
that decays to 0), label every visited state with the expert's one-step action (PIBT with running
priorities and the swap technique, ``dcc_core.planning.expert.PIBTLabeler``), aggregate the labelled chunks in a
FIFO dataset, and train on sequences: burn-in from the stored hidden state, then truncated BPTT over
``seq_len`` steps with the recurrent state, both communication rounds, and the request masks the
rollout's own decision causal unit chose (replayed, like the paper's learner). The loss is
cross-entropy on Q / temperature, so ``argmax Q`` is the imitated action and the Q gaps stay near the
scale of returns for stage 2.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dcc_core.data.instances import Curriculum
from dcc_core.policy.model import DCCNet
from dcc_core.train.common import (
    Collector,
    CollectorConfig,
    Counters,
    WeightAverage,
    imitation_loss,
    load_checkpoint,
    retune_curriculum,
    rng_state,
    save_atomic,
    set_rng_state,
    to_tensors,
    train_loop,
    unroll,
)
from dcc_core.train.config import ImitationConfig, check, from_dict, to_dict
from dcc_core.train.replay import PrioritizedSequenceReplay, SequenceBatch


class ImitationTrainer:
    """Holds the whole state of a run, so that a checkpoint restores it and ``update`` continues it."""

    tag = "imitation"

    def __init__(self, config: ImitationConfig, save_dataset: bool = False) -> None:
        self.config = config
        check(config)  # trainers built from Python get the CLI's range checks too
        torch.set_num_threads(config.num_threads)
        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        self.net = DCCNet()
        # channels_last convolutions are ~25% faster on this CPU; state_dict keys and values are unchanged.
        self.net.obs_encoder.to(memory_format=torch.channels_last)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=config.lr)
        self.curriculum = Curriculum(config.curriculum)
        self.dataset = PrioritizedSequenceReplay(
            capacity=config.dataset_capacity, chunk_len=config.seq_len, burn_in=config.burn_in, n_step=0,
            max_agents=max_team(config), alpha=config.priority_alpha, beta=0.0, seed=config.seed)
        self.collector = Collector(collector_config(config), self.curriculum, self.rng)
        self.updates = 0
        self.counters = Counters()
        self.ema = WeightAverage(self.net, config.ema_decay) if config.ema_decay > 0 else None
        self.lr_start_update = 0
        self.recent: list[tuple[bool, int]] = []
        self.save_dataset = save_dataset  # the dataset is large (GBs at full capacity): off by default

    # ---- the two halves of the loop -------------------------------------------------------------
    def expert_prob(self) -> float:
        c = self.config
        frac = min(1.0, self.updates / max(1, c.beta_decay_updates))
        return c.beta_start + (c.beta_end - c.beta_start) * frac

    def collect(self, steps: int) -> None:
        self.net.eval()
        for _ in range(steps):
            chunks, stats = self.collector.step(self.net, expert_prob=self.expert_prob())
            for chunk in chunks:
                self.dataset.add(chunk)
            self.recent += self.counters.count(self.config.num_envs, stats)

    def buffer_size(self) -> int:
        return len(self.dataset)

    def loss(self, batch: SequenceBatch) -> tuple[torch.Tensor, float, np.ndarray]:
        """Mean cross-entropy, accuracy, and each learned step's largest cross-entropy over its agents
        (B, seq_len), the step's priority when ``priority_alpha`` > 0."""
        tb = to_tensors(batch)
        learned = tb.learn[:, :, None] & tb.agent_mask[:, None, :]
        if self.config.premessage_weight > 0:
            q, q_pre = unroll(self.net, tb, premessage=True)  # (B, W, n, 5) each
        else:
            q, q_pre = unroll(self.net, tb), None
        per_entry, mask = imitation_loss(q, tb.labels, learned, self.config.temperature, reduction="none")
        accuracy = float((q[mask].argmax(-1) == tb.labels[mask]).float().mean())
        entry = torch.zeros(mask.shape)
        entry[mask] = per_entry.detach()
        window = slice(batch.burn_in, batch.burn_in + batch.index.shape[1])
        loss = per_entry.mean()
        if q_pre is not None:
            loss = loss + self.config.premessage_weight * imitation_loss(q_pre, tb.labels, learned,
                                                                         self.config.temperature)[0]
        return loss, accuracy, entry.amax(-1)[:, window].numpy()

    def update(self) -> dict[str, float]:
        self.net.train()
        batch = self.dataset.sample(self.config.batch_size, self.config.seq_len)
        loss, accuracy, step_loss = self.loss(batch)
        if self.config.priority_alpha > 0:  # revisit the states the learner gets most wrong
            self.dataset.update_priorities(batch.index, step_loss)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.net.parameters(), self.config.grad_clip)
        for group in self.optimizer.param_groups:
            group["lr"] = self.current_lr()
        self.optimizer.step()
        self.updates += 1
        if self.ema is not None:
            self.ema.update(self.net)
        return {"loss": float(loss.detach()), "accuracy": accuracy, "grad_norm": float(grad_norm),
                "beta": self.expert_prob()}

    def progress(self, metrics: dict[str, float]) -> str:
        return f"acc {metrics['accuracy']:.3f} beta {metrics['beta']:.2f}" + self.counters.restarts()

    def current_lr(self) -> float:
        """Constant ``lr``, or a cosine decay to ``lr_final`` over ``lr_decay_updates`` from this run's start,
        after a linear warm-up from ``lr / 10`` over ``lr_warmup_updates``."""
        return scheduled_lr(self.config, self.updates - self.lr_start_update)

    # ---- checkpoints ----------------------------------------------------------------------------
    def state_dict(self, with_dataset: bool = False) -> dict[str, Any]:
        state = {
            "kind": "imitation", "config": to_dict(self.config), "model": self.net.state_dict(),
            "optimizer": self.optimizer.state_dict(), "curriculum": self.curriculum.state_dict(),
            "counters": {"updates": self.updates, **vars(self.counters)}, "rng": rng_state(self.rng),
            "lr_start_update": self.lr_start_update,
        }
        if self.ema is not None:
            state["ema_model"] = self.ema.state_dict()
        if with_dataset:
            state["dataset"] = self.dataset.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.net.load_state_dict(state["model"])
        if "optimizer" in state:
            self.optimizer.load_state_dict(state["optimizer"])
            for group in self.optimizer.param_groups:
                group["lr"] = self.config.lr
        if "curriculum" in state:
            self.curriculum = retune_curriculum(Curriculum.from_state_dict(state["curriculum"]),
                                                self.config.curriculum)
            self.collector.curriculum = self.curriculum
        counters = dict(state.get("counters", {}))
        self.updates = int(counters.pop("updates", 0))
        self.counters = Counters(**counters)
        # A resume that changes the schedule starts its decay here; one that keeps it continues it.
        same_schedule = all(state.get("config", {}).get(k, 0) == getattr(self.config, k)
                            for k in ("lr", "lr_final", "lr_decay_updates", "lr_warmup_updates"))
        self.lr_start_update = state.get("lr_start_update", 0) if same_schedule else self.updates
        if self.ema is not None:
            self.ema.load(state)
        if "rng" in state:
            set_rng_state(self.rng, state["rng"])
        if "dataset" in state:
            self.dataset.load_state_dict(state["dataset"])
        self.collector.slots.clear()  # in-flight episodes are not saved; fresh ones start

    def save(self, path: Path) -> None:
        save_atomic(self.state_dict(self.save_dataset), path)


def max_team(config: ImitationConfig) -> int:
    """The largest team any episode of ``config`` can have (the dataset's agent axis)."""
    teams = [config.curriculum.max_agents]
    if config.large_team_prob > 0:
        teams.append(config.large_team_max)
    if config.crowd_prob > 0:
        teams.append(config.crowd_max_agents)
    return max(teams)


def collector_config(config: ImitationConfig, teacher: str | None = None) -> CollectorConfig:
    """The collector of ``config``'s expert stream (``teacher``: another labeler's name for a second stream)."""
    teacher = config.teacher if teacher is None else teacher
    return CollectorConfig(
        num_envs=config.num_envs, chunk_len=config.seq_len, burn_in=config.burn_in, n_step=0,
        comm_mode=config.comm_mode, label_with_expert=True, frontier_prob=config.frontier_prob,
        hard_start_prob=config.hard_start_prob, large_team_prob=config.large_team_prob,
        large_team_max=config.large_team_max, stall_steps=config.stall_steps,
        teacher="pibt" if teacher == "shield" else teacher, teacher_config=config.plan,
        expert_episode_prob=config.expert_episode_prob, ddg_prob=config.ddg_prob,
        ddg_expert_steps=config.ddg_expert_steps, crowd_prob=config.crowd_prob,
        crowd_sizes=(config.crowd_min_size, config.crowd_max_size),
        crowd_agents=(config.crowd_min_agents, config.crowd_max_agents))


def scheduled_lr(config: ImitationConfig, since_start: int) -> float:
    """The rate ``since_start`` updates into a schedule: warm-up, then constant or a cosine decay."""
    c = config
    if c.lr_warmup_updates > 0 and since_start < c.lr_warmup_updates:
        return c.lr * (0.1 + 0.9 * since_start / c.lr_warmup_updates)
    if c.lr_final <= 0 or c.lr_decay_updates <= 0:
        return c.lr
    frac = min(1.0, (since_start - c.lr_warmup_updates) / c.lr_decay_updates)
    return c.lr_final + 0.5 * (c.lr - c.lr_final) * (1.0 + math.cos(math.pi * frac))


def start_from(trainer: ImitationTrainer, path: Path, config: ImitationConfig) -> bool:
    """Take an earlier run's weights (and moving average) and, if it stored one, its curriculum; True if it did."""
    state = load_checkpoint(path)
    trainer.net.load_state_dict(state["model"])
    if trainer.ema is not None:
        trainer.ema.load({"model": state["model"]})
    if "curriculum" not in state:
        return False
    # Continue from what the earlier run unlocked, judged by this run's window.
    trainer.curriculum = retune_curriculum(Curriculum.from_state_dict(state["curriculum"]), config.curriculum)
    trainer.collector.curriculum = trainer.curriculum
    return True


def run(config: ImitationConfig, run_dir: Path, resume: Path | None = None,
        init_from: Path | None = None, save_dataset: bool = False) -> ImitationTrainer:
    """Train (``common.train_loop``), checkpointing to ``run_dir/checkpoint.pt``; resumable."""
    trainer = ImitationTrainer(config, save_dataset)
    if resume is not None:
        trainer.load_state_dict(load_checkpoint(resume))
    elif init_from is not None:
        start_from(trainer, init_from, config)
    train_loop(trainer, config, Path(run_dir))
    return trainer


def config_from_checkpoint(path: Path) -> ImitationConfig:
    return from_dict(ImitationConfig, load_checkpoint(path)["config"])

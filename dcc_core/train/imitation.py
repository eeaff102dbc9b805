"""Stage 1 of the local recipe: DAgger imitation through the whole DCC network.

Read top to bottom: roll out the learner (the expert's joint action replaces it with a probability beta
that decays to 0), label every visited state with the expert's one-step action (PIBT with running
priorities and the swap technique, ``dcc_core.expert.PIBTLabeler``), aggregate the labelled chunks in a
FIFO dataset, and train on sequences: burn-in from the stored hidden state, then truncated BPTT over
``seq_len`` steps with the recurrent state, both communication rounds, and the request masks the
rollout's own decision causal unit chose (replayed, like the paper's learner). The loss is
cross-entropy on Q / temperature, so ``argmax Q`` is the imitated action and the Q gaps stay near the
scale of returns for stage 2.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dcc_core.instances import Curriculum
from dcc_core.model import DCCNet
from dcc_core.train.common import (
    Collector,
    CollectorConfig,
    RunLogger,
    WeightAverage,
    frontier,
    imitation_loss,
    load_checkpoint,
    retune_curriculum,
    rng_state,
    save_atomic,
    set_rng_state,
    to_tensors,
    unroll,
)
from dcc_core.train.config import ImitationConfig, from_dict, to_dict
from dcc_core.train.replay import PrioritizedSequenceReplay, SequenceBatch


@dataclass
class Counters:
    updates: int = 0
    env_steps: int = 0
    episodes: int = 0
    wall_s: float = 0.0


class ImitationTrainer:
    """Holds the whole state of a run, so that a checkpoint restores it and ``update`` continues it."""

    def __init__(self, config: ImitationConfig) -> None:
        self.config = config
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
            max_agents=config.curriculum.max_agents, alpha=0.0, beta=0.0, seed=config.seed)
        self.collector = Collector(
            CollectorConfig(num_envs=config.num_envs, chunk_len=config.seq_len, burn_in=config.burn_in,
                            n_step=0, comm_mode=config.comm_mode, label_with_expert=True,
                            frontier_prob=config.frontier_prob),
            self.curriculum, self.rng)
        self.counters = Counters()
        self.ema = WeightAverage(self.net, config.ema_decay) if config.ema_decay > 0 else None
        self.lr_start_update = 0
        self.recent: dict[str, list[float]] = {"success": [], "steps": []}

    # ---- the two halves of the loop -------------------------------------------------------------
    def expert_prob(self) -> float:
        c = self.config
        frac = min(1.0, self.counters.updates / max(1, c.beta_decay_updates))
        return c.beta_start + (c.beta_end - c.beta_start) * frac

    def collect(self, steps: int) -> None:
        self.net.eval()
        for _ in range(steps):
            chunks, stats = self.collector.step(self.net, expert_prob=self.expert_prob())
            for chunk in chunks:
                self.dataset.add(chunk)
            self.counters.env_steps += self.config.num_envs
            for st in stats:
                self.counters.episodes += 1
                self.recent["success"].append(float(st.success))
                self.recent["steps"].append(float(st.steps))

    def loss(self, batch: SequenceBatch) -> tuple[torch.Tensor, float]:
        tb = to_tensors(batch)
        q = unroll(self.net, tb)  # (B, W, n, 5)
        loss, mask = imitation_loss(q, tb.labels, tb.learn[:, :, None] & tb.agent_mask[:, None, :],
                                    self.config.temperature)
        accuracy = float((q[mask].argmax(-1) == tb.labels[mask]).float().mean())
        return loss, accuracy

    def update(self) -> dict[str, float]:
        self.net.train()
        batch = self.dataset.sample(self.config.batch_size, self.config.seq_len)
        loss, accuracy = self.loss(batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.net.parameters(), self.config.grad_clip)
        for group in self.optimizer.param_groups:
            group["lr"] = self.current_lr()
        self.optimizer.step()
        self.counters.updates += 1
        if self.ema is not None:
            self.ema.update(self.net)
        return {"loss": float(loss.detach()), "accuracy": accuracy, "grad_norm": float(grad_norm)}

    def current_lr(self) -> float:
        """Constant ``lr``, or a cosine decay to ``lr_final`` over ``lr_decay_updates`` from this run's start."""
        c = self.config
        if c.lr_final <= 0 or c.lr_decay_updates <= 0:
            return c.lr
        frac = min(1.0, (self.counters.updates - self.lr_start_update) / c.lr_decay_updates)
        return c.lr_final + 0.5 * (c.lr - c.lr_final) * (1.0 + math.cos(math.pi * frac))

    # ---- checkpoints ----------------------------------------------------------------------------
    def state_dict(self, with_dataset: bool = False) -> dict[str, Any]:
        state = {
            "kind": "imitation", "config": to_dict(self.config), "model": self.net.state_dict(),
            "optimizer": self.optimizer.state_dict(), "curriculum": self.curriculum.state_dict(),
            "counters": vars(self.counters).copy(), "rng": rng_state(self.rng),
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
        self.counters = Counters(**state.get("counters", {}))
        # A resume that changes the schedule starts its decay here; one that keeps it continues it.
        same_schedule = all(state.get("config", {}).get(k) == getattr(self.config, k)
                            for k in ("lr", "lr_final", "lr_decay_updates"))
        self.lr_start_update = state.get("lr_start_update", 0) if same_schedule else self.counters.updates
        if self.ema is not None:
            self.ema.load(state)
        if "rng" in state:
            set_rng_state(self.rng, state["rng"])
        if "dataset" in state:
            self.dataset.load_state_dict(state["dataset"])
        self.collector.slots.clear()  # in-flight episodes are not saved; fresh ones start

    def save(self, path: Path, with_dataset: bool = False) -> None:
        save_atomic(self.state_dict(with_dataset), path)


def run(config: ImitationConfig, run_dir: Path, resume: Path | None = None,
        init_from: Path | None = None, save_dataset: bool = False) -> ImitationTrainer:
    """The training loop: collect, update, log, checkpoint to ``run_dir/checkpoint.pt``; resumable."""
    run_dir = Path(run_dir)
    trainer = ImitationTrainer(config)
    if resume is not None:
        trainer.load_state_dict(load_checkpoint(resume))
    elif init_from is not None:
        trainer.net.load_state_dict(load_checkpoint(init_from)["model"])
    logger = RunLogger(run_dir, config.log_interval_s, start_updates=trainer.counters.updates)
    started = time.monotonic()
    wall0 = trainer.counters.wall_s
    last_ckpt = time.monotonic()
    metrics: dict[str, float] = {}
    losses: list[float] = []
    c = config

    def out_of_time() -> bool:
        return c.max_wall_s > 0 and time.monotonic() - started >= c.max_wall_s

    try:
        while trainer.counters.updates < c.total_updates and not out_of_time():
            trainer.collect(c.collect_steps)
            if len(trainer.dataset) < c.learning_starts:
                continue
            for _ in range(c.updates_per_collect):
                metrics = trainer.update()
                losses.append(metrics["loss"])
            trainer.counters.wall_s = wall0 + time.monotonic() - started
            u = trainer.counters.updates
            logger.scalars(u, {f"imitation/{k}": v for k, v in metrics.items()}
                           | {"imitation/beta": trainer.expert_prob()})
            if logger.due():
                rec = trainer.recent
                succ = float(np.mean(rec["success"])) if rec["success"] else float("nan")
                steps = float(np.mean(rec["steps"])) if rec["steps"] else float("nan")
                logger.scalars(u, {"episodes/success": succ, "episodes/steps": steps,
                                   "buffer/size": len(trainer.dataset)})
                logger.progress(u, f"loss {np.mean(losses):.3f} acc {metrics['accuracy']:.3f} "
                                   f"beta {trainer.expert_prob():.2f} episodes {trainer.counters.episodes} "
                                   f"success {succ:.2f} steps {steps:.0f} buffer {len(trainer.dataset)} "
                                   f"env_steps {trainer.counters.env_steps} curriculum: {frontier(trainer.curriculum)}")
                losses.clear()
                trainer.recent = {"success": [], "steps": []}
            if time.monotonic() - last_ckpt >= c.checkpoint_interval_s:
                trainer.save(run_dir / "checkpoint.pt", save_dataset)
                last_ckpt = time.monotonic()
    finally:  # also on Ctrl-C / SIGINT: the work since the last periodic checkpoint is kept
        trainer.counters.wall_s = wall0 + time.monotonic() - started
        trainer.save(run_dir / "checkpoint.pt", save_dataset)
        logger.close()
    return trainer


def config_from_checkpoint(path: Path) -> ImitationConfig:
    return from_dict(ImitationConfig, load_checkpoint(path)["config"])

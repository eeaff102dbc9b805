"""Stage 2 of the local recipe: in-process Q-learning fine-tuning from the imitation weights.

Read top to bottom: ``num_envs`` vectorised envs explore with the Ape-X epsilon ladder (one epsilon per
env), their chunks go to the same prioritized sequence replay as Ape-X's, and the same ``QLearner`` (the
paper's 2-step max target, target net, MSE, Adam, clip) learns from all agents' transitions (the paper
learns agent 0's only; here the others' encoder passes are paid for anyway). No Ray: this machine has 2
cores, and one process stepping all envs in one batched network call uses them best.
"""

from __future__ import annotations

import time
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
    load_checkpoint,
    retune_curriculum,
    rng_state,
    save_atomic,
    set_rng_state,
)
from dcc_core.train.config import FinetuneConfig, to_dict
from dcc_core.train.qlearn import QLearner
from dcc_core.train.replay import PrioritizedSequenceReplay


def epsilon_ladder(base: float, alpha: float, count: int) -> np.ndarray:
    """Ape-X's per-actor exploration rates base^(1 + alpha k / (count - 1))."""
    if count <= 1:
        return np.array([base])
    return base ** (1.0 + alpha * np.arange(count) / (count - 1))


class FinetuneTrainer:
    def __init__(self, config: FinetuneConfig) -> None:
        self.config = c = config
        torch.set_num_threads(c.num_threads)
        torch.manual_seed(c.seed)
        self.rng = np.random.default_rng(c.seed)
        net = DCCNet()
        net.obs_encoder.to(memory_format=torch.channels_last)
        self.learner = QLearner(net, c.gamma, c.replay.n_step, c.lr, c.lr_milestones, c.lr_gamma, c.grad_clip,
                                c.target_update_interval, c.learn_agent0_only)
        self.learner.heads_only_updates = c.heads_only_updates
        self.learner.imitation_weight = c.imitation_weight
        self.learner.imitation_temperature = c.imitation_temperature
        r = c.replay
        self.replay = PrioritizedSequenceReplay(r.capacity, r.chunk_len, r.burn_in, r.n_step, r.max_agents,
                                                r.hidden_size, r.alpha, r.beta, r.priority_eps, seed=c.seed)
        self.curriculum = Curriculum(c.curriculum)
        self.collector = Collector(CollectorConfig(c.num_envs, r.chunk_len, r.burn_in, r.n_step, c.comm_mode,
                                                   label_with_expert=c.imitation_weight > 0,
                                                   frontier_prob=c.frontier_prob),
                                   self.curriculum, self.rng)
        self.epsilons = epsilon_ladder(c.epsilon_base, c.epsilon_alpha, c.num_envs)
        self.ema = WeightAverage(self.net, c.ema_decay) if c.ema_decay > 0 else None
        self.env_steps = 0
        self.episodes = 0
        self.wall_s = 0.0
        self.recent: list[tuple[bool, int]] = []

    @property
    def net(self) -> DCCNet:
        return self.learner.net

    def collect(self, steps: int) -> None:
        self.net.eval()
        for _ in range(steps):
            chunks, stats = self.collector.step(self.net, epsilons=self.epsilons)
            for chunk in chunks:
                self.replay.add(chunk)
            self.env_steps += self.config.num_envs
            self.episodes += len(stats)
            self.recent += [(s.success, s.steps) for s in stats]

    def update(self) -> dict[str, float]:
        batch = self.replay.sample(self.config.batch_size, self.config.learn_len)
        metrics, index, td_abs = self.learner.update(batch)
        self.replay.update_priorities(index, td_abs)
        if self.ema is not None:
            self.ema.update(self.net)
        return metrics

    def state_dict(self, with_replay: bool = False) -> dict[str, Any]:
        state = {"kind": "finetune", "config": to_dict(self.config), **self.learner.state_dict(),
                 "curriculum": self.curriculum.state_dict(), "rng": rng_state(self.rng),
                 "counters": {"env_steps": self.env_steps, "episodes": self.episodes, "wall_s": self.wall_s}}
        if self.ema is not None:
            state["ema_model"] = self.ema.state_dict()
        if with_replay:
            state["replay"] = self.replay.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any], weights_only: bool = False) -> None:
        """Restore a run; ``weights_only`` starts a new run from another run's weights (and curriculum)."""
        if weights_only:
            self.learner.net.load_state_dict(state["model"])
            self.learner.sync_target()
        else:
            self.learner.load_state_dict(state)
            counters = state.get("counters", {})
            self.env_steps = int(counters.get("env_steps", 0))
            self.episodes = int(counters.get("episodes", 0))
            self.wall_s = float(counters.get("wall_s", 0.0))
            if "rng" in state:
                set_rng_state(self.rng, state["rng"])
            if "replay" in state:
                self.replay.load_state_dict(state["replay"])
        if self.ema is not None:
            self.ema.load(state)
        if "curriculum" in state:
            # The fine-tuning curriculum keeps what imitation unlocked but judges it by its own window.
            self.curriculum = retune_curriculum(Curriculum.from_state_dict(state["curriculum"]),
                                                self.config.curriculum)
            self.collector.curriculum = self.curriculum
        self.collector.slots.clear()


def run(config: FinetuneConfig, run_dir: Path, resume: Path | None = None,
        save_replay: bool = False) -> FinetuneTrainer:
    run_dir = Path(run_dir)
    trainer = FinetuneTrainer(config)
    if resume is not None:
        trainer.load_state_dict(load_checkpoint(resume))
    elif config.init_from:
        trainer.load_state_dict(load_checkpoint(config.init_from), weights_only=True)
    logger = RunLogger(run_dir, config.log_interval_s, start_updates=trainer.learner.updates)
    started, wall0, last_ckpt = time.monotonic(), trainer.wall_s, time.monotonic()
    c = config
    losses: list[float] = []
    metrics: dict[str, float] = {}
    try:
        while trainer.learner.updates < c.total_updates:
            if c.max_wall_s > 0 and time.monotonic() - started >= c.max_wall_s:
                break
            trainer.collect(c.collect_steps)
            if len(trainer.replay) < c.learning_starts:
                continue
            for _ in range(c.updates_per_collect):
                metrics = trainer.update()
                losses.append(metrics["loss"])
            trainer.wall_s = wall0 + time.monotonic() - started
            u = trainer.learner.updates
            logger.scalars(u, {f"finetune/{k}": v for k, v in metrics.items()})
            if logger.due():
                succ = float(np.mean([s for s, _ in trainer.recent])) if trainer.recent else float("nan")
                steps = float(np.mean([t for _, t in trainer.recent])) if trainer.recent else float("nan")
                logger.scalars(u, {"episodes/success": succ, "episodes/steps": steps,
                                   "buffer/size": len(trainer.replay)})
                logger.progress(u, f"loss {np.mean(losses):.4f} td {metrics['td_abs']:.3f} "
                                   f"imitation {metrics['imitation_loss']:.3f} episodes "
                                   f"{trainer.episodes} success {succ:.2f} steps {steps:.0f} "
                                   f"buffer {len(trainer.replay)} "
                                   f"env_steps {trainer.env_steps} curriculum: {frontier(trainer.curriculum)}")
                losses.clear()
                trainer.recent.clear()
            if time.monotonic() - last_ckpt >= c.checkpoint_interval_s:
                save_atomic(trainer.state_dict(save_replay), run_dir / "checkpoint.pt")
                last_ckpt = time.monotonic()
    finally:  # also on Ctrl-C / SIGINT: the work since the last periodic checkpoint is kept
        trainer.wall_s = wall0 + time.monotonic() - started
        save_atomic(trainer.state_dict(save_replay), run_dir / "checkpoint.pt")
        logger.close()
    return trainer

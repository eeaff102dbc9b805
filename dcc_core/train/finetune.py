"""Stage 2 of the local recipe: in-process Q-learning fine-tuning from the imitation weights.

Read top to bottom: ``num_envs`` vectorised envs explore with the Ape-X epsilon ladder (one epsilon per
env), their chunks go to the same prioritized sequence replay as Ape-X's, and the same ``QLearner`` (the
paper's 2-step max target, target net, MSE, Adam, clip) learns from all agents' transitions (the paper
learns agent 0's only; here the others' encoder passes are paid for anyway). No Ray: this machine has 2
cores, and one process stepping all envs in one batched network call uses them best.
"""

from __future__ import annotations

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
    load_checkpoint,
    retune_curriculum,
    rng_state,
    save_atomic,
    set_rng_state,
    train_loop,
)
from dcc_core.train.config import FinetuneConfig, check, to_dict
from dcc_core.train.qlearn import QLearner
from dcc_core.train.replay import PrioritizedSequenceReplay


def epsilon_ladder(base: float, alpha: float, count: int) -> np.ndarray:
    """Ape-X's per-actor exploration rates base^(1 + alpha k / (count - 1))."""
    if count <= 1:
        return np.array([base])
    return base ** (1.0 + alpha * np.arange(count) / (count - 1))


class FinetuneTrainer:
    tag = "finetune"

    def __init__(self, config: FinetuneConfig, save_replay: bool = False) -> None:
        self.config = c = config
        check(c)  # trainers built from Python get the CLI's range checks too
        torch.set_num_threads(c.num_threads)
        torch.manual_seed(c.seed)
        self.rng = np.random.default_rng(c.seed)
        net = DCCNet()
        net.obs_encoder.to(memory_format=torch.channels_last)
        self.learner = QLearner(net, c.gamma, c.replay.n_step, c.lr, c.lr_milestones, c.lr_gamma, c.grad_clip,
                                c.target_update_interval, c.learn_agent0_only,
                                value_fit_updates=c.value_fit_updates, value_fit_lr=c.value_fit_lr,
                                heads_only_updates=c.heads_only_updates, imitation_weight=c.imitation_weight,
                                imitation_temperature=c.imitation_temperature,
                                imitation_margin=c.imitation_margin, td_weight=c.td_weight)
        r = c.replay
        self.replay = PrioritizedSequenceReplay(r.capacity, r.chunk_len, r.burn_in, r.n_step, r.max_agents,
                                                r.hidden_size, r.alpha, r.beta, r.priority_eps, seed=c.seed)
        self.curriculum = Curriculum(c.curriculum)
        self.collector = Collector(CollectorConfig(c.num_envs, r.chunk_len, r.burn_in, r.n_step, c.comm_mode,
                                                   label_with_expert=c.imitation_weight > 0,
                                                   frontier_prob=c.frontier_prob,
                                                   large_team_prob=c.large_team_prob,
                                                   large_team_max=c.large_team_max,
                                                   hard_start_prob=c.hard_start_prob),
                                   self.curriculum, self.rng)
        self.epsilons = epsilon_ladder(c.epsilon_base, c.epsilon_alpha, c.num_envs)
        self.ema = WeightAverage(self.net, c.ema_decay) if c.ema_decay > 0 else None
        self.counters = Counters()
        self.recent: list[tuple[bool, int]] = []
        self.save_replay = save_replay

    @property
    def net(self) -> DCCNet:
        return self.learner.net

    @property
    def updates(self) -> int:
        return self.learner.updates

    def buffer_size(self) -> int:
        return len(self.replay)

    def collect(self, steps: int) -> None:
        self.net.eval()
        for _ in range(steps):
            chunks, stats = self.collector.step(self.net, epsilons=self.epsilons)
            for chunk in chunks:
                self.replay.add(chunk)
            self.recent += self.counters.count(self.config.num_envs, stats)

    def update(self) -> dict[str, float]:
        batch = self.replay.sample(self.config.batch_size, self.config.learn_len)
        metrics, index, td_abs = self.learner.update(batch)
        self.replay.update_priorities(index, td_abs)
        if self.ema is not None:
            self.ema.update(self.net)
        return metrics

    def progress(self, metrics: dict[str, float]) -> str:
        return f"td {metrics['td_abs']:.3f} imitation {metrics['imitation_loss']:.3f}" + self.counters.restarts()

    def save(self, path: Path) -> None:
        save_atomic(self.state_dict(self.save_replay), path)

    def state_dict(self, with_replay: bool = False) -> dict[str, Any]:
        state = {"kind": "finetune", "config": to_dict(self.config), **self.learner.state_dict(),
                 "curriculum": self.curriculum.state_dict(), "rng": rng_state(self.rng),
                 "counters": vars(self.counters).copy()}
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
            self.counters = Counters(**state.get("counters", {}))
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
    """Train (``common.train_loop``), checkpointing to ``run_dir/checkpoint.pt``; resumable."""
    trainer = FinetuneTrainer(config, save_replay)
    if resume is not None:
        trainer.load_state_dict(load_checkpoint(resume))
    elif config.init_from:
        trainer.load_state_dict(load_checkpoint(config.init_from), weights_only=True)
    train_loop(trainer, config, Path(run_dir))
    return trainer

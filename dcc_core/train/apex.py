"""The paper's recipe: Ape-X on Ray (16 actors, one prioritized sequence replay, one learner).

Read top to bottom: ``ReplayServer`` wraps the shared ``PrioritizedSequenceReplay``; each ``Actor`` runs
the shared ``Collector`` on one env with its own epsilon (only agent 0 explores), refreshes its weights
every ``actor_update_interval`` steps and pushes finished chunks to the replay (new chunks get the running
maximum priority); the ``Learner`` (on the GPU when there is one) samples windows, applies the shared
``QLearner`` update and sends the new priorities back. The driver owns the curriculum (actors report their
episodes to it and receive the unlocked settings with their weights), logs and checkpoints.
``ray.init()`` starts a local Ray unless ``ray_address`` names a cluster.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import ray
import torch

from dcc_core.data.instances import Curriculum, Setting
from dcc_core.policy.model import DCCNet
from dcc_core.train.common import (
    Collector,
    CollectorConfig,
    EpisodeStat,
    RunLogger,
    frontier,
    load_checkpoint,
    save_atomic,
)
from dcc_core.train.config import ApexConfig, to_dict
from dcc_core.train.qlearn import QLearner
from dcc_core.train.replay import Chunk, PrioritizedSequenceReplay, SequenceBatch


class ReplayServer:
    def __init__(self, config: ApexConfig) -> None:
        r = config.replay
        self.learning_starts = config.learning_starts
        self.buffer = PrioritizedSequenceReplay(r.capacity, r.chunk_len, r.burn_in, r.n_step, r.max_agents,
                                                r.hidden_size, r.alpha, r.beta, r.priority_eps, seed=config.seed)

    def add(self, chunks: list[Chunk]) -> None:
        for chunk in chunks:
            self.buffer.add(chunk)

    def sample(self, batch_size: int, learn_len: int) -> SequenceBatch | None:
        """A batch, or None until ``learning_starts`` transitions are stored."""
        if self.buffer.steps_added < self.learning_starts or len(self.buffer) == 0:
            return None
        return self.buffer.sample(batch_size, learn_len)

    def update_priorities(self, index: np.ndarray, td_abs: np.ndarray) -> None:
        self.buffer.update_priorities(index, td_abs)

    def stats(self) -> dict[str, int]:
        return {"size": len(self.buffer), "steps_added": self.buffer.steps_added}


class Actor:
    def __init__(self, config: ApexConfig, index: int, replay: Any) -> None:
        torch.set_num_threads(1)
        torch.manual_seed(config.seed + 1000 + index)
        r = config.replay
        self.replay = replay
        self.epsilon = config.epsilon(index)
        self.net = DCCNet().eval()
        self.curriculum = Curriculum(config.curriculum)
        self.collector = Collector(
            CollectorConfig(num_envs=1, chunk_len=r.chunk_len, burn_in=r.burn_in, n_step=r.n_step,
                            comm_mode=config.comm_mode, explore_agent0_only=config.explore_agent0_only,
                            report_to_curriculum=False),
            self.curriculum, np.random.default_rng(config.seed + 1000 + index))

    def collect(self, weights: dict[str, torch.Tensor], settings: list[Setting], steps: int) -> list[EpisodeStat]:
        """``steps`` env steps with the given weights and unlocked settings; chunks go to the replay."""
        self.net.load_state_dict(weights)
        self.curriculum.settings = [tuple(s) for s in settings]
        stats: list[EpisodeStat] = []
        chunks: list[Chunk] = []
        for _ in range(steps):
            new_chunks, new_stats = self.collector.step(self.net, epsilons=self.epsilon)
            chunks += new_chunks
            stats += new_stats
        if chunks:
            self.replay.add.remote(chunks)
        return stats


class Learner:
    def __init__(self, config: ApexConfig, replay: Any) -> None:
        torch.set_num_threads(config.num_threads)
        torch.manual_seed(config.seed)
        device = "cuda" if torch.cuda.is_available() else "cpu"
        c = config
        self.config, self.replay = c, replay
        self.q = QLearner(DCCNet(), c.gamma, c.replay.n_step, c.lr, c.lr_milestones, c.lr_gamma, c.grad_clip,
                          c.target_update_interval, c.learn_agent0_only, device)
        self._next_batch = None

    def weights(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().cpu() for k, v in self.q.net.state_dict().items()}

    def train(self, num_updates: int) -> dict[str, float]:
        """Up to ``num_updates`` updates (the next batch is prefetched while one trains)."""
        metrics: dict[str, float] = {}
        for _ in range(num_updates):
            if self.q.updates >= self.config.total_updates:
                break
            ref = self._next_batch or self.replay.sample.remote(self.config.batch_size, self.config.learn_len)
            batch = ray.get(ref)
            self._next_batch = self.replay.sample.remote(self.config.batch_size, self.config.learn_len)
            if batch is None:  # still filling up to learning_starts
                self._next_batch = None
                time.sleep(0.2)
                break
            metrics, index, td_abs = self.q.update(batch)
            self.replay.update_priorities.remote(index, td_abs)
        return {**metrics, "updates": float(self.q.updates)}

    def state_dict(self) -> dict[str, Any]:
        return {k: (v if not isinstance(v, dict) else _to_cpu(v)) for k, v in self.q.state_dict().items()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.q.load_state_dict(state)


def _to_cpu(tree: Any) -> Any:
    if isinstance(tree, torch.Tensor):
        return tree.detach().cpu()
    if isinstance(tree, dict):
        return {k: _to_cpu(v) for k, v in tree.items()}
    if isinstance(tree, list):
        return [_to_cpu(v) for v in tree]
    return tree


def run(config: ApexConfig, run_dir: Path, resume: Path | None = None) -> dict[str, Any]:
    """Drive actors and learner until ``total_updates``; returns the final counters."""
    run_dir = Path(run_dir)
    if not ray.is_initialized():
        ray.init(address=config.ray_address, include_dashboard=False, log_to_driver=False)
    gpus = 1 if torch.cuda.is_available() else 0
    replay = ray.remote(ReplayServer).options(num_cpus=0).remote(config)
    learner = ray.remote(Learner).options(num_cpus=0, num_gpus=gpus).remote(config, replay)
    curriculum = Curriculum(config.curriculum)
    counters = {"env_steps": 0, "episodes": 0, "wall_s": 0.0}
    if resume is not None:
        state = load_checkpoint(resume)
        ray.get(learner.load_state_dict.remote(state))
        if "curriculum" in state:
            curriculum = Curriculum.from_state_dict(state["curriculum"])
        counters.update(state.get("counters", {}))
    actors = [ray.remote(Actor).options(num_cpus=config.actor_num_cpus).remote(config, k, replay)
              for k in range(config.num_actors)]
    logger = RunLogger(run_dir, config.log_interval_s)

    def checkpoint() -> None:
        state = {"kind": "apex", "config": to_dict(config), **ray.get(learner.state_dict.remote()),
                 "curriculum": curriculum.state_dict(), "counters": dict(counters)}
        save_atomic(state, run_dir / "checkpoint.pt")

    started, wall0, last_ckpt = time.monotonic(), float(counters["wall_s"]), time.monotonic()
    weights = learner.weights.remote()
    interval = config.actor_update_interval
    pending = {a.collect.remote(weights, curriculum.settings, interval): a for a in actors}
    train_ref = learner.train.remote(config.learner_updates_per_call)
    updates, metrics, recent = 0, {}, []
    try:
        while updates < config.total_updates:
            ready, _ = ray.wait([train_ref, *pending], num_returns=1)
            for ref in ready:
                if ref == train_ref:
                    metrics = ray.get(ref)
                    updates = int(metrics["updates"])
                    weights = learner.weights.remote()
                    train_ref = learner.train.remote(config.learner_updates_per_call)
                    logger.scalars(updates, {f"apex/{k}": v for k, v in metrics.items() if k != "updates"})
                else:
                    actor = pending.pop(ref)
                    stats: list[EpisodeStat] = ray.get(ref)
                    counters["env_steps"] += interval
                    for s in stats:
                        counters["episodes"] += 1
                        recent.append(s)
                        if s.setting in curriculum.history:
                            curriculum.report(s.setting, s.success)
                    pending[actor.collect.remote(weights, curriculum.settings, interval)] = actor
            counters["wall_s"] = wall0 + time.monotonic() - started
            if logger.due():
                buf = ray.get(replay.stats.remote())
                succ = float(np.mean([s.success for s in recent])) if recent else float("nan")
                logger.scalars(updates, {"episodes/success": succ, "buffer/size": buf["size"]})
                logger.progress(updates, f"loss {metrics.get('loss', float('nan')):.4f} buffer {buf['size']} "
                                         f"env_steps {counters['env_steps']} episodes {counters['episodes']} "
                                         f"success {succ:.2f} curriculum: {frontier(curriculum)}")
                recent.clear()
            if time.monotonic() - last_ckpt >= config.checkpoint_interval_s:
                checkpoint()
                last_ckpt = time.monotonic()
        ray.get(train_ref)
        counters["wall_s"] = wall0 + time.monotonic() - started
        checkpoint()
    finally:
        logger.close()
        for a in actors:
            ray.kill(a)
        ray.kill(learner)
        ray.kill(replay)
    return {"updates": updates, **counters, "curriculum": curriculum.state_dict()}

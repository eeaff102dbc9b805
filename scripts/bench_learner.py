#!/usr/bin/env python
"""Benchmark one Q-learning update on CPU: the paper's learner batch against the small-machine path's.

The paper's checkpoint took 150k updates of 128 sequences (20 burn-in steps + 1 learned step, teams up to 16 agents,
``ApexConfig``'s defaults); ``dcc-train finetune`` takes batches of 8. This times ``QLearner.update`` (the
paper's TD loss, forward and backward through the whole network, the target network's forward) on synthetic
batches of 16-agent windows whose agents all see each other (offsets within the field of view), with a share
``--request-share`` of the pairs requesting, and prints the median seconds per update and what 150k updates
would take on this machine for the learner alone (no actors, no replay).

    .venv/bin/python scripts/bench_learner.py --batches 8 128 --runs 3 --threads 1
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from dcc_core.policy.model import DCCNet
from dcc_core.policy.protocol import HIDDEN_SIZE
from dcc_core.train.config import ApexConfig
from dcc_core.train.qlearn import QLearner
from dcc_core.train.replay import SequenceBatch

PAPER_UPDATES = 150_000


def synthetic_batch(rng: np.random.Generator, batch: int, agents: int, burn_in: int,
                    request_share: float) -> SequenceBatch:
    """``batch`` windows of ``burn_in`` + 1 steps, every agent within every other's field of view."""
    w, n = burn_in + 1, agents
    steps = np.arange(w)[None].repeat(batch, 0)
    return SequenceBatch(
        obs=rng.random((batch, w, n, 6, 9, 9)) < 0.3, last_act=rng.integers(0, 5, (batch, w, n)),
        positions=rng.integers(0, 5, (batch, w, n, 2)), requests=rng.random((batch, w, n, n)) < request_share,
        actions=rng.integers(0, 5, (batch, w, n)), rewards=rng.random((batch, w, n)).astype(np.float32),
        labels=rng.integers(0, 5, (batch, w, n)), done=np.zeros((batch, w), bool), valid=np.ones((batch, w), bool),
        learn=steps >= burn_in, start=steps == 0, hidden0=np.zeros((batch, n, HIDDEN_SIZE), np.float32),
        agent_mask=np.ones((batch, n), bool), weights=np.ones(batch, np.float32),
        index=np.zeros((batch, 1), np.int64), burn_in=burn_in)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[8, 128], help="sequences per update")
    parser.add_argument("--agents", type=int, default=16)
    parser.add_argument("--request-share", type=float, default=0.05, help="share of agent pairs that request")
    parser.add_argument("--runs", type=int, default=3, help="timed updates per batch size, after one warm-up")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if min(args.batches) < 1 or args.runs < 1 or args.threads < 1 or args.agents < 1:
        parser.error("--batches, --runs, --threads and --agents must be positive")
    torch.set_num_threads(args.threads)
    paper = ApexConfig()
    burn_in = paper.replay.burn_in
    rng = np.random.default_rng(0)
    print(f"{args.agents} agents, {burn_in} burn-in + 1 learned step, {args.threads} thread(s), median of "
          f"{args.runs} updates after one warm-up")
    for size in args.batches:
        learner = QLearner(DCCNet(), paper.gamma, paper.replay.n_step, paper.lr, paper.lr_milestones, paper.lr_gamma,
                           paper.grad_clip, paper.target_update_interval, learn_agent0_only=True)
        batch = synthetic_batch(rng, size, args.agents, burn_in, args.request_share)
        times = []
        for _ in range(args.runs + 1):
            started = time.perf_counter()
            learner.update(batch)
            times.append(time.perf_counter() - started)
        median = statistics.median(times[1:])
        print(f"batch {size:4d}: {median:6.2f} s per update; {PAPER_UPDATES:,} updates: "
              f"{PAPER_UPDATES * median / 3600:8.1f} h ({PAPER_UPDATES * median / 86400:.1f} days)")


if __name__ == "__main__":
    main()

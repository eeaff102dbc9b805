#!/usr/bin/env python
"""Where a checkpoint fails: its greedy rollouts of a test set, the failed cases' end states, and how far
its actions agree there with the labels DAgger trains on (PIBT's one-step action along the same rollout).

Per failed case: the agents still off their goals at the step limit; how many agents (off goal, on goal)
moved in the last ``--window`` steps (0 and 0: a frozen deadlock); and the share of the last ``--window``
steps' actions that match PIBT's label, for the agents off and on their goals. A frozen deadlock whose
on-goal agents disagree with the labels is the "neighbour on its goal never yields" failure; one whose
off-goal agents disagree is a head-on standoff that PIBT's priorities would break.

    .venv/bin/python scripts/diagnose_failures.py models/train_checkpoint.pt \\
        --test-set data/validation/seed8/40length_16agents_0.3density.pth.gz --cases 60
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dcc_core.data import testsets
from dcc_core.planning.expert import PIBTLabeler
from dcc_core.policy.model import DCCNet
from dcc_core.train.export import net_from_checkpoint
from dcc_core.world.mapf import MAPFWorld


@dataclass
class Failure:
    case: int
    off_goal: int
    moving_off: int  # off-goal agents that moved in the window
    moving_on: int  # on-goal agents that moved in the window
    agree_off: float  # share of off-goal agents' actions equal to PIBT's label, over the window
    agree_on: float


@torch.no_grad()
def rollout(net: DCCNet, case: tuple[np.ndarray, np.ndarray, np.ndarray], seed: int, window: int) -> Failure | None:
    world = MAPFWorld(*case)
    labeler = PIBTLabeler(world.grid, world.goals, dist=world.goal_distances, seed=seed)
    hidden = torch.zeros(world.num_agents, net.hidden_size)
    positions, match, off_goal = [], [], []
    while not world.done and world.t < world.max_steps:
        obs, onehot = world.observe()
        labels = labeler(world.positions)
        q, hidden_next, _ = net.forward_batch(torch.from_numpy(obs)[None], torch.from_numpy(onehot)[None],
                                              torch.from_numpy(world.positions)[None], hidden[None])
        actions = q[0].argmax(-1).numpy()
        positions.append(world.positions.copy())
        match.append(actions == labels)
        off_goal.append(~world.on_goal())
        world.step(actions)
        hidden = hidden_next[0]
    if world.done:
        return None
    moved = (np.array(positions[-window:]) != world.positions).any(axis=(0, 2))
    off_now = ~world.on_goal()
    match_w, off_w = np.array(match[-window:]), np.array(off_goal[-window:])
    return Failure(seed, int(off_now.sum()), int((moved & off_now).sum()), int((moved & ~off_now).sum()),
                   float(match_w[off_w].mean()) if off_w.any() else float("nan"),
                   float(match_w[~off_w].mean()) if (~off_w).any() else float("nan"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path, help="a dcc-train checkpoint (full or compact)")
    parser.add_argument("--test-set", type=Path, required=True)
    parser.add_argument("--cases", type=int, default=None, help="first N cases (default: all)")
    parser.add_argument("--window", type=int, default=100, help="last steps looked at (default: 100)")
    args = parser.parse_args(argv)
    if args.window < 1 or (args.cases is not None and args.cases < 1):
        print("diagnose_failures: error: --window and --cases must be positive", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    try:
        net = net_from_checkpoint(args.checkpoint, "model").eval()
        cases = testsets.load(args.test_set)[:args.cases]
    except ValueError as error:
        print(f"diagnose_failures: error: {error}", file=sys.stderr)
        return 2
    failures = []
    print("| case | agents off goal | moving in window: off / on goal | label agreement: off / on goal |")
    print("|---|---|---|---|")
    for i, case in enumerate(cases):
        failure = rollout(net, case, i, args.window)
        if failure is not None:
            failures.append(failure)
            print(f"| {i} | {failure.off_goal} | {failure.moving_off} / {failure.moving_on} "
                  f"| {failure.agree_off:.2f} / {failure.agree_on:.2f} |", flush=True)
    frozen = sum(f.moving_off == 0 and f.moving_on == 0 for f in failures)
    print(f"\nfailed {len(failures)} of {len(cases)}; frozen (nobody moved in the last {args.window} steps) "
          f"{frozen}; agents off goal per failure {np.mean([f.off_goal for f in failures]) if failures else 0:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

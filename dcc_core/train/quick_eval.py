"""A fast in-training check of a network on test cases: all cases of a set stepped together.

``dcc-eval`` is the reference evaluation (case by case, exported TorchScript policy); this loop batches
the unfinished cases of a set into one ``forward_batch`` call per step, so a checkpoint can be judged in a
minute while training runs. Same metrics: success rate, average steps (a failure counts the limit), and
average communication count (request pairs summed over the episode).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from dcc_core.policy.model import DCCNet
from dcc_core.world.mapf import MAPFWorld


@torch.no_grad()
def evaluate_net(net: DCCNet, cases: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], comm_mode: str = "dcc",
                 batch_size: int = 50) -> dict[str, float]:
    net.eval()
    steps, comms, success = [], [], []
    for lo in range(0, len(cases), batch_size):
        worlds = [MAPFWorld(*case) for case in cases[lo:lo + batch_size]]
        hidden = [torch.zeros(w.num_agents, net.hidden_size) for w in worlds]
        count = [0] * len(worlds)
        active = [i for i, w in enumerate(worlds) if not w.done]
        while active:
            obs, onehot = zip(*(worlds[i].observe() for i in active), strict=True)
            positions = np.stack([worlds[i].positions for i in active])
            q, h_next, requests = net.forward_batch(
                torch.from_numpy(np.stack(obs)), torch.from_numpy(np.stack(onehot)), torch.from_numpy(positions),
                torch.stack([hidden[i] for i in active]), None, None, comm_mode)
            actions = q.argmax(-1).numpy()
            per_case = requests.sum((1, 2)).tolist()
            still = []
            for k, i in enumerate(active):
                worlds[i].step(actions[k])
                hidden[i] = h_next[k]
                count[i] += int(per_case[k])
                if not worlds[i].done and worlds[i].t < worlds[i].max_steps:
                    still.append(i)
            active = still
        for w, c in zip(worlds, count, strict=True):
            success.append(w.done)
            steps.append(w.t if w.done else w.max_steps)
            comms.append(c)
    return {"success": float(np.mean(success)), "avg_steps": float(np.mean(steps)),
            "avg_comm": float(np.mean(comms)), "cases": len(cases)}

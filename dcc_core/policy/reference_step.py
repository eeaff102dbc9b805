"""The swarm's decision step in one process: every agent's propose / answer / decide, messages routed by id.

This is the exact baseline a ROS swarm (one process per agent) is compared with: each agent's calls
get the inputs its node would get, neighbours and senders in ascending id, so with
:func:`dcc_core.policy.per_agent.configure_determinism` in every process the outputs are bit-identical.
"""

from __future__ import annotations

import torch
from torch import Tensor

from dcc_core.policy.file import Policy
from dcc_core.policy.per_agent import DCCPolicy
from dcc_core.world.mapf import fov_neighbours


def per_agent_step(policy: Policy | DCCPolicy | torch.jit.ScriptModule, obs: Tensor, last_act: Tensor,
                   positions: Tensor, hidden: Tensor, comm_mode: str = "") -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Every agent's propose / answer / decide in this process, messages routed by id.

    Same inputs and outputs as ``DCCNet.step`` / ``step_batched``: obs (n,6,9,9), last_act (n,5),
    positions (n,2), hidden (n,256) -> (actions (n,) long, q (n,5), requests (r,2) sorted,
    hidden_next (n,256)). ``policy``: a loaded :class:`Policy`, a scripted or an eager :class:`DCCPolicy`.
    """
    num_agents = obs.shape[0]
    if positions.shape != (num_agents, 2) or last_act.shape[0] != num_agents or hidden.shape[0] != num_agents:
        raise ValueError(f"obs, last_act, positions and hidden must describe the same {num_agents} agents, got "
                         f"{list(obs.shape)}, {list(last_act.shape)}, {list(positions.shape)}, {list(hidden.shape)}")
    positions = positions.to(torch.long)
    # The world's field of view (ids ascending, offsets neighbour - self), as each agent's node gets it.
    in_view = [(torch.from_numpy(ids), torch.from_numpy(off))
               for ids, off in fov_neighbours(positions.numpy(), int(policy.fov_radius))]
    with torch.inference_mode():  # the outputs below are built outside it: ordinary tensors
        neighbours = [ids for ids, _ in in_view]
        proposals = [policy.propose(obs[i], last_act[i], in_view[i][1], hidden[i], comm_mode)
                     for i in range(num_agents)]
        requested = [neighbours[i][proposals[i][1]].tolist() for i in range(num_agents)]
        requesters: list[list[int]] = [[] for _ in range(num_agents)]
        for i in range(num_agents):  # ascending i: each receiver's requesters come out sorted
            for j in requested[i]:
                requesters[j].append(i)
        e1 = []
        for j in range(num_agents):
            senders = requesters[j]
            e1.append(policy.answer(proposals[j][0], _stack([proposals[i][0] for i in senders], hidden),
                                    positions[j] - positions[senders].reshape(-1, 2)))
        actions, qs, hidden_next = [], [], []
        for i in range(num_agents):
            repliers = requested[i]
            action, q, h = policy.decide(e1[i], _stack([e1[j] for j in repliers], hidden),
                                         positions[i] - positions[repliers].reshape(-1, 2))
            actions.append(action)
            qs.append(q)
            hidden_next.append(h)
    pairs = [(i, j) for i in range(num_agents) for j in requested[i]]
    return (torch.tensor(actions, dtype=torch.long), torch.stack(qs),
            torch.tensor(pairs, dtype=torch.long).reshape(-1, 2), torch.stack(hidden_next))


def _stack(vectors: list[Tensor], like: Tensor) -> Tensor:
    if not vectors:
        return like.new_zeros((0, like.shape[-1]))
    return torch.stack(vectors)

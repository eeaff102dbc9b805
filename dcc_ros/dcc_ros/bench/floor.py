"""The messaging floor: agents that replay a recorded run's decisions instead of running the policy.

`python -m dcc_ros.bench.floor` is `dcc_agent` with a recorded run (`policy:=RUN/trace.jsonl`) in place of a
policy file: each agent gets a `ReplayPolicy`, whose `propose` requests exactly the neighbours the agent
requested at that step of the recorded run and whose `decide` returns its recorded action, with zero vectors
as messages. Run against the same instance, the swarm then moves as the recorded run did and exchanges the
same messages, of the same sizes, through the same nodes; what it costs is the protocol's messaging alone,
without the network.
"""

from __future__ import annotations

import sys

import torch

from dcc_core.data.trace import read_trace
from dcc_core.world.grid import NUM_ACTIONS
from dcc_ros.wire import MESSAGE_SIZE


class ReplayPolicy:
    """One agent's recorded decisions, behind the policy's interface. The step is carried in the hidden
    state (the node resets it to zeros at an episode's start and feeds back what `decide` returns)."""

    hidden_size = MESSAGE_SIZE
    comm_mode = "dcc"

    def __init__(self, agent_id: int, records: list[dict]) -> None:
        self.cells = [tuple(r["positions"][agent_id]) for r in records]
        # Every agent's cell at each step: a neighbour's offset names it without its id.
        self.occupant = [{tuple(p): j for j, p in enumerate(r["positions"])} for r in records]
        self.requested = [{j for i, j in r["requests"] if i == agent_id} for r in records]
        self.actions = [int(r.get("proposed", r["actions"])[agent_id]) for r in records]
        self.e = torch.zeros(MESSAGE_SIZE)
        self.q = torch.zeros(NUM_ACTIONS)

    def _step(self, hidden: torch.Tensor) -> int:
        return min(int(hidden[0]), len(self.actions) - 1)

    def propose(self, obs: torch.Tensor, last_act: torch.Tensor, nbr_offsets: torch.Tensor, hidden: torch.Tensor,
                comm_mode: str = "") -> tuple[torch.Tensor, torch.Tensor]:
        t = self._step(hidden)
        x, y = self.cells[t]
        mask = [self.occupant[t].get((x + dx, y + dy)) in self.requested[t] for dx, dy in nbr_offsets.tolist()]
        self.hidden_next = hidden.clone()
        self.hidden_next[0] = t + 1
        return self.e, torch.tensor(mask, dtype=torch.bool)

    def answer(self, e_self: torch.Tensor, req_msgs: torch.Tensor, req_offsets: torch.Tensor) -> torch.Tensor:
        return self.e

    def decide(self, e1_self: torch.Tensor, reply_msgs: torch.Tensor, reply_offsets: torch.Tensor
               ) -> tuple[int, torch.Tensor, torch.Tensor]:
        t = int(self.hidden_next[0]) - 1
        return self.actions[t], self.q, self.hidden_next


def replay_policies(trace_path: str, agent_ids: list[int]) -> dict[int, ReplayPolicy]:
    records = read_trace(trace_path)
    if not records:
        raise ValueError(f"trace {trace_path} holds no steps")
    return {i: ReplayPolicy(i, records) for i in agent_ids}


def main(argv: list[str] | None = None) -> int:
    """`dcc_agent` with replaying agents: `policy:=RUN/trace.jsonl` names the recorded run (`dcc-swarm
    --agent-main dcc_ros.bench.floor --policy RUN/trace.jsonl ...` starts these instead of dcc_agent)."""
    from dcc_core.policy import configure_determinism
    from dcc_ros.agent_node import main as agent_main

    configure_determinism(1)  # as a policy-running agent process is set up
    torch.set_grad_enabled(False)
    return agent_main(argv, replay_policies)


if __name__ == "__main__":
    sys.exit(main())

"""Lists of agent ids as flags and parameters give them: '3', '0,2,5', '4-7', '0-3,8'."""

from __future__ import annotations


def parse_agent_ids(text: str, num_agents: int | None = None) -> list[int]:
    """The ids `text` names, ascending and each once; with `num_agents`, each must lie in [0, num_agents).
    Raises ValueError naming the problem."""
    ids: set[int] = set()
    try:
        for part in filter(None, (p.strip() for p in text.split(","))):
            lo, _, hi = part.partition("-")
            ids.update(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise ValueError(f"agent ids must be ids or ranges like 0-3,8, got {text!r}") from None
    if not ids:
        raise ValueError(f"no agent id given in {text!r}")
    chosen = sorted(ids)
    if num_agents is not None and (chosen[0] < 0 or chosen[-1] >= num_agents):
        raise ValueError(f"agent id {chosen[0] if chosen[0] < 0 else chosen[-1]} out of range for "
                         f"num_agents={num_agents}")
    return chosen

"""The per-step trace format shared by `dcc-eval --trace` and the ROS swarm's `trace.jsonl`.

One JSON line per step and case: positions before the step, the actions applied, the rewards, and the
sorted (requester, receiver) pairs of the step; under a shield (``dcc_core.planning.shield``) also ``proposed``, the
agents' own actions, which the shield turned into the applied ones. The two producers are compared line by line.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import IO

import numpy as np

# One step as the producers hand it over: (step, positions before, actions applied, rewards, requests, proposed).
TraceStep = tuple[int, np.ndarray, np.ndarray, np.ndarray, list[tuple[int, int]], np.ndarray | None]


def trace_record(case: int, step: int, positions: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
                 requests: Iterable[tuple[int, int]], proposed: np.ndarray | None = None) -> dict:
    record = {
        "case": int(case),
        "step": int(step),
        "positions": np.asarray(positions, dtype=np.int64).tolist(),
        "actions": np.asarray(actions, dtype=np.int64).tolist(),
        "rewards": [round(float(r), 6) for r in np.asarray(rewards, dtype=np.float32)],
        "requests": sorted([int(i), int(j)] for i, j in requests),
    }
    if proposed is not None:
        record["proposed"] = np.asarray(proposed, dtype=np.int64).tolist()
    return record


class TraceWriter:
    """Appends trace lines and flushes each one, so a crash leaves every finished step on disk."""

    def __init__(self, path: str | Path | None) -> None:
        self._fh: IO[str] | None = open(path, "a", buffering=1) if path else None  # noqa: SIM115

    def write(self, case: int, step: int, positions: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
              requests: Iterable[tuple[int, int]], proposed: np.ndarray | None = None) -> None:
        if self._fh is not None:
            record = trace_record(case, step, positions, actions, rewards, requests, proposed)
            self._fh.write(json.dumps(record) + "\n")
            self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def read_trace(path: str | Path) -> list[dict]:
    with open(path) as fh:
        return [json.loads(line) for line in fh if line.strip()]

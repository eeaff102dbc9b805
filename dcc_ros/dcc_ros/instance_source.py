"""Which MAPF instance the simulator runs: a test-set case, or a seeded random instance."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dcc_core.instances import random_instance


def load_instance(test_set: str, case: int, map_size: int, num_agents: int, seed: int,
                  density: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`test_set` non-empty: case `case` of that file; else a random instance from `seed`."""
    if test_set:
        from dcc_core.testsets import load

        if not Path(test_set).exists():
            raise FileNotFoundError(f"test set {test_set} does not exist")
        cases = load(test_set)
        if not 0 <= case < len(cases):
            raise ValueError(f"case {case} out of range: {test_set} holds {len(cases)} cases")
        return cases[case]
    return random_instance(np.random.default_rng(seed), map_size, num_agents, density)

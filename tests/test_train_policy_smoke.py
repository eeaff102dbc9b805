"""The shipped policy (models/dcc_policy.pt) loads through dcc-eval's path and solves small fixed cases."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dcc_core.data.instances import random_instance
from dcc_core.evaluate import LearnedPolicy, run_case

POLICY = Path(__file__).resolve().parents[1] / "models" / "dcc_policy.pt"


@pytest.mark.skipif(not POLICY.is_file(), reason="models/dcc_policy.pt not built yet")
@pytest.mark.parametrize("comm_mode", ["dcc"])
def test_shipped_policy_solves_small_fixed_instances(comm_mode):
    policy = LearnedPolicy(str(POLICY), comm_mode, "batched")
    assert str(policy.policy.comm_mode) == "dcc"
    solved = []
    for seed in range(6):  # fixed, not selected: 4 agents on 10x10, density 0.3
        grid, starts, goals = random_instance(np.random.default_rng([2026, seed]), 10, 4, density=0.3)
        result = run_case(policy, seed, grid, starts, goals)
        solved.append(result.success)
        if result.success:
            assert result.steps < 256
    assert sum(solved) >= 5, f"solved {sum(solved)} of 6 small cases"

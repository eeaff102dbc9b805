"""The paper's Ape-X recipe on a real (local, 2-CPU) Ray: a short run end to end, and its config."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dcc_core.data.instances import CurriculumConfig
from dcc_core.policy.model import DCCNet
from dcc_core.train.config import ApexConfig, ReplayConfig
from dcc_core.train.finetune import epsilon_ladder


def test_paper_defaults_and_epsilon_ladder():
    config = ApexConfig()
    assert (config.num_actors, config.batch_size, config.learning_starts) == (16, 128, 50000)
    assert (config.replay.capacity, config.replay.chunk_len, config.replay.burn_in) == (262144, 64, 20)
    assert config.lr_milestones == (40000, 80000) and config.target_update_interval == 1750
    assert config.epsilon(0) == pytest.approx(0.4)
    assert config.epsilon(15) == pytest.approx(0.4 ** 8)
    assert np.allclose(epsilon_ladder(0.4, 7.0, 16), [config.epsilon(k) for k in range(16)])


def test_short_apex_run_on_ray(tmp_path):
    ray = pytest.importorskip("ray")
    from dcc_core.train import apex

    config = ApexConfig(
        num_actors=2, batch_size=4, learn_len=1, learning_starts=64, total_updates=150,
        target_update_interval=50, actor_update_interval=16, num_threads=1, actor_num_cpus=0.5,
        learner_updates_per_call=20, checkpoint_interval_s=1e9, log_interval_s=1e9,
        replay=ReplayConfig(capacity=1024, chunk_len=16, burn_in=4, n_step=2, max_agents=4),
        curriculum=CurriculumConfig(start_agents=1, start_size=10, max_agents=4, max_size=15, window=5))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        result = apex.run(config, tmp_path / "apex")  # a hang is caught by pytest-timeout (pyproject.toml)
    finally:
        ray.shutdown()
    assert result["updates"] == 150
    assert result["env_steps"] >= 64 and result["episodes"] > 0
    state = torch.load(tmp_path / "apex" / "checkpoint.pt", weights_only=False)
    assert state["updates"] == 150 and state["kind"] == "apex"
    net = DCCNet()
    net.load_state_dict(state["model"])
    moved = any(not torch.equal(a, b) for a, b in zip(net.state_dict().values(), DCCNet().state_dict().values(),
                                                     strict=True))
    assert moved
    assert state["scheduler"]["last_epoch"] == 150

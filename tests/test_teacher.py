"""The planning teacher labels with the expert's plan from the learner's own configuration, replans only
when the rollout has left the plan, falls back to PIBT without a plan, and drives the collector's windows."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dcc_core.data.instances import Curriculum, CurriculumConfig, random_instance
from dcc_core.planning.teacher import PlanningTeacher, TeacherConfig, plan_labels
from dcc_core.policy.model import DCCNet
from dcc_core.train.common import Collector, CollectorConfig
from dcc_core.train.config import ImitationConfig, check
from dcc_core.world.grid import STAY
from dcc_core.world.mapf import MAPFWorld


def _instance(seed: int = 3, size: int = 16, agents: int = 12):
    return random_instance(np.random.default_rng(seed), size, agents, density=0.2)


def test_plan_labels_follow_a_legal_plan_that_reaches_the_goals():
    grid, starts, goals = _instance()
    actions, configs, makespan = plan_labels(grid, starts, goals, horizon=200, time_limit_s=5.0)
    assert makespan is not None and makespan <= 200
    world = MAPFWorld(grid, starts, goals, max_steps=256)
    for t in range(makespan):
        assert np.array_equal(world.positions, configs[t])
        result = world.step(actions[t])
        assert not result.collided.any(), f"the plan collides at step {t}"
    assert world.on_goal().all()
    assert (actions[makespan:] == STAY).all()  # padded with waits on the goals


def test_teacher_replans_only_off_the_plan_and_at_most_every_k_steps():
    grid, starts, goals = _instance()
    cfg = TeacherConfig(horizon=6, relabel_every=3, time_limit_s=5.0)
    teacher = PlanningTeacher(grid, goals, config=cfg)
    world = MAPFWorld(grid, starts, goals)
    for _ in range(6):  # following the teacher: one plan serves its whole horizon
        world.step(teacher(world.positions))
    assert teacher.calls == 1
    teacher(world.positions)  # the horizon is used up: a second plan
    assert teacher.calls == 2 and teacher.replanned
    # Leave the plan: everyone stays. The teacher labels nothing until relabel_every steps after its plan.
    still = np.full(len(starts), STAY)
    world.step(still)
    for _ in range(2):
        labels = teacher(world.positions)
        assert (labels == -1).all() and not teacher.replanned
        world.step(still)
    labels = teacher(world.positions)
    assert teacher.replanned and teacher.calls == 3 and (labels >= 0).all()
    assert teacher.makespans[0][0] == 0 and all(m is not None for _, m in teacher.makespans)


def test_without_a_plan_the_teacher_falls_back_to_pibt():
    # Two agents that must pass each other in a corridor with no room: LaCAM proves there is no plan.
    grid = np.ones((3, 5), np.int64)
    grid[1, 1:4] = 0
    starts, goals = np.array([[1, 1], [1, 2]]), np.array([[1, 2], [1, 1]])
    actions, configs, makespan = plan_labels(grid, starts, goals, horizon=4, time_limit_s=2.0)
    assert makespan is None
    world = MAPFWorld(grid, starts, goals)
    for t in range(4):  # the fallback is PIBT's rollout from this configuration: legal steps
        result = world.step(actions[t])
        assert not result.collided.any()
        assert np.array_equal(world.positions, configs[t + 1])
    assert actions.shape == (4, 2)
    teacher = PlanningTeacher(grid, goals)
    assert (teacher(starts) >= 0).all() and teacher.fallbacks == 1


def test_worst_window_is_where_the_predicted_finish_rose_most():
    grid, _, goals = _instance()
    teacher = PlanningTeacher(grid, goals)
    teacher.makespans = [(0, 40), (8, 33), (16, 40), (24, 30), (32, None), (40, 30)]
    # finish times 40, 41, 56, 54, -, 70: the largest rise (16) follows the plan made at step 24
    assert teacher.worst_window() == 24
    teacher.makespans = [(0, 40), (8, 33), (16, 26)]
    assert teacher.worst_window() is None  # never rose by more than 3


def test_collector_runs_teacher_windows_expert_episodes_and_ddg_restarts():
    torch.manual_seed(0)
    config = CollectorConfig(num_envs=4, chunk_len=8, burn_in=2, n_step=0, label_with_expert=True,
                             teacher="plan", teacher_config=TeacherConfig(horizon=4, relabel_every=4),
                             expert_episode_prob=0.5, ddg_prob=0.5, episode_limit=40)
    curriculum = Curriculum(CurriculumConfig(start_agents=6, start_size=12))
    collector = Collector(config, curriculum, np.random.default_rng(1))
    net = DCCNet().eval()  # untrained: it stalls, so the teacher's finish times rise
    chunks, stats = [], []
    for _ in range(160):
        c, s = collector.step(net, expert_prob=0.5)
        chunks += c
        stats += s
    labels = np.concatenate([ch.labels.ravel() for ch in chunks])
    assert (labels >= 0).any() and (labels == -1).any()  # plans label some steps; off-plan steps wait
    expert_runs = [s for s in stats if s.expert_episode]
    assert expert_runs and all(s.success for s in expert_runs)  # the teacher's own episodes reach the goals
    assert collector.ddg_starts, "stalled learner episodes give DDG restart points"
    assert any(s.hard_start for s in stats)


def test_unknown_teacher_is_refused_by_name():
    with pytest.raises(ValueError, match="--teacher must be one of pibt, plan"):
        check(ImitationConfig(teacher="lacam"))

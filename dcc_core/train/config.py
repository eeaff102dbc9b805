"""Typed hyper-parameter sets, one dataclass per training algorithm.

``ApexConfig`` holds the paper's recipe (facts file, "Training recipe") as its defaults. ``ImitationConfig``
and ``FinetuneConfig`` are the two stages of the recipe that fits a 2-core machine: DAgger imitation through
the whole DCC network, then in-process Q-learning fine-tuning with the paper's loss.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from dcc_core.data.instances import CurriculumConfig
from dcc_core.planning.teacher import TeacherConfig


@dataclass
class ReplayConfig:
    """Prioritized sequence replay, stored as fixed-size chunks of consecutive steps of one episode."""

    capacity: int = 262144  # learnable steps (chunks * chunk_len)
    chunk_len: int = 64
    burn_in: int = 20
    n_step: int = 2
    alpha: float = 0.6
    beta: float = 0.4
    max_agents: int = 16
    hidden_size: int = 256
    priority_eps: float = 1e-6


@dataclass
class ApexConfig:
    """Ape-X on Ray, exactly the paper's settings by default."""

    name: str = "apex"
    seed: int = 0
    num_actors: int = 16
    epsilon_base: float = 0.4
    epsilon_alpha: float = 7.0
    explore_agent0_only: bool = True  # only agent 0 explores and is learned from; others give context
    learn_agent0_only: bool = True
    actor_update_interval: int = 200  # actor env steps between weight refreshes
    gamma: float = 0.99
    lr: float = 2e-4
    lr_milestones: tuple[int, ...] = (40000, 80000)
    lr_gamma: float = 0.5
    grad_clip: float = 40.0
    batch_size: int = 128
    learn_len: int = 1  # learned steps per sampled sequence after burn-in (paper: one step)
    learning_starts: int = 50000
    target_update_interval: int = 1750
    total_updates: int = 150000
    comm_mode: str = "dcc"
    checkpoint_interval_s: float = 300.0
    log_interval_s: float = 30.0
    num_threads: int = 2
    ray_address: str | None = None
    actor_num_cpus: float = 1.0  # Ray CPU reservation per actor (spreads actors over a cluster)
    learner_updates_per_call: int = 50  # learner updates between driver bookkeeping rounds
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)

    def epsilon(self, actor_index: int) -> float:
        """Ape-X exploration ladder epsilon_k = base^(1 + alpha * k / (K - 1))."""
        if self.num_actors <= 1:
            return self.epsilon_base
        return self.epsilon_base ** (1.0 + self.epsilon_alpha * actor_index / (self.num_actors - 1))


@dataclass
class ShieldTeacherConfig:
    """``--teacher shield``: labels from CS-PIBT over the learner's own Q values (``dcc_core.train.shield_teacher``)."""

    # Share of each batch's sequences drawn from the one-step PIBT stream the shipped weights came from; the rest
    # from the shield stream. Kept the majority, as MAPF-GPT-DDG keeps its original data.
    pibt_share: float = 0.7
    dataset_capacity: int = 8192  # the shield stream's own dataset, in learnable steps
    # The shield's settings, as ``dcc-eval --shield cs-pibt`` runs it (``dcc_core.planning.shield.ShieldConfig``).
    stall_steps: int = 8
    rescue_after: int = 24  # 0: no rescue
    rescue_steps: int = 16
    rescue_iterations: int = 4000
    label_on_goal: bool = False  # also label agents standing on their goals (by default only off-goal agents)
    # > 0: both streams' imitation term is DQfD's large-margin loss with this margin instead of the cross-entropy
    # (zero where the label already leads by the margin), so imitating moves only the actions it disagrees with.
    margin: float = 0.0


@dataclass
class GuardConfig:
    """The guard rails of a run (``dcc_core.train.guard``): validation with rollback, and a probe of flips."""

    val_every: int = 0  # > 0: validate every that many updates (and at the start); 0: no validation
    # Comma-separated validation files, each FILE or FILE:N (its first N cases); only data/validation is accepted,
    # never the test sets. A 64-agent case costs ~10x a 32-agent one (failures run all 256 steps).
    val_sets: str = ("data/validation/seed11/40length_32agents_0.3density.pth.gz,"
                     "data/validation/seed12/40length_64agents_0.3density.pth.gz")
    val_cases: int = 0  # first that many cases of each set; 0: all
    # Roll back to the best checkpoint, and cut the rate by lr_cut, after this many validations in a row fell by
    # more than rollback_se standard errors (of the difference) below the best.
    rollback_se: float = 2.0
    rollback_patience: int = 2
    lr_cut: float = 0.5
    probe_windows: int = 8  # fixed windows per stream whose greedy actions are compared with those at the start
    probe_every: int = 20  # updates between probe checks


@dataclass
class ImitationConfig:
    """DAgger through the whole recurrent, communicating network (local recipe, stage 1)."""

    name: str = "imitation"
    seed: int = 0
    num_envs: int = 8  # vectorised envs rolled out together in one batched network call
    comm_mode: str = "dcc"
    seq_len: int = 32  # learned steps per training sequence (truncated BPTT)
    burn_in: int = 8
    batch_size: int = 12  # sequences per update
    dataset_capacity: int = 65536  # aggregated dataset, in learnable steps
    # > 0: sample sequences in proportion to (largest cross-entropy of their first step over its agents) ** alpha,
    # new chunks at the running maximum, as prioritized replay does with |TD|; 0 = uniform.
    priority_alpha: float = 0.0
    lr: float = 5e-4
    lr_final: float = 0.0  # > 0: lr decays by cosine from `lr` to this over `lr_decay_updates` after resume
    lr_decay_updates: int = 0
    # > 0: the rate rises linearly from a tenth of ``lr`` to ``lr`` over this many updates before the decay; a fresh
    # Adam's first steps are its largest (its moments start at zero), and they land on trained weights.
    lr_warmup_updates: int = 0
    ema_decay: float = 0.0  # > 0: keep an exponential moving average of the weights (exported with --weights ema)
    grad_clip: float = 40.0
    temperature: float = 0.1  # CE is on Q / temperature so Q gaps stay near return scale
    # > 0: add this times the same cross-entropy on the pre-message Q (the head on the GRU output before the
    # message rounds), whose argmax the decision causal unit compares: otherwise no loss targets it.
    premessage_weight: float = 0.0
    beta_start: float = 1.0  # probability of executing the expert's action per env step
    beta_end: float = 0.0
    beta_decay_updates: int = 600
    updates_per_collect: int = 3  # updates between rollout rounds
    collect_steps: int = 32  # env steps per rollout round
    learning_starts: int = 2048  # learnable steps in the dataset before updates
    total_updates: int = 100000
    max_wall_s: float = 0.0  # 0 = no wall-clock limit
    checkpoint_interval_s: float = 240.0
    log_interval_s: float = 30.0
    num_threads: int = 2
    frontier_prob: float = 0.5  # half the episodes from the newest unlocked settings: reach 16 agents sooner
    hard_start_prob: float = 0.0  # > 0: that share of episodes restarts a recent failure shortly before it stalled
    # > 0: that share of episodes has a team beyond the curriculum's largest, uniform in (its largest team,
    # large_team_max] agents on its largest map, labelled by the expert like the rest (the dataset is sized for them).
    large_team_prob: float = 0.0
    large_team_max: int = 32
    stall_steps: int = 0  # > 0: label agents stalled that long off goal with an order they can observe
    # "pibt": one-step PIBT labels every state (beta per step); "plan": the planning teacher (LaCAM plans from the
    # learner's own configuration, ``dcc_core.planning.teacher``), beta per window of ``plan.horizon`` steps.
    teacher: str = "pibt"
    plan: TeacherConfig = field(default_factory=TeacherConfig)
    expert_episode_prob: float = 0.0  # "plan": share of episodes that are the teacher's own trajectories
    ddg_prob: float = 0.0  # "plan": share of episodes restarting a learner episode's worst window (MAPF-GPT-DDG)
    ddg_expert_steps: int = 32  # the teacher drives that many steps of such a restart
    shield: ShieldTeacherConfig = field(default_factory=ShieldTeacherConfig)
    # > 0: that share of episodes is a crowd, a small dense map with a large team (``CollectorConfig.crowd_prob``).
    crowd_prob: float = 0.0
    crowd_min_size: int = 16
    crowd_max_size: int = 24
    crowd_min_agents: int = 16
    crowd_max_agents: int = 64
    guard: GuardConfig = field(default_factory=GuardConfig)
    # The expert drives early episodes, so the learner meets the big settings sooner with a short window.
    curriculum: CurriculumConfig = field(default_factory=lambda: CurriculumConfig(window=20, pass_rate=0.8))


@dataclass
class FinetuneConfig:
    """In-process Q-learning from imitation weights with the paper's loss (local recipe, stage 2)."""

    name: str = "finetune"
    seed: int = 0
    num_envs: int = 8
    comm_mode: str = "dcc"
    epsilon_base: float = 0.4
    epsilon_alpha: float = 7.0
    learn_agent0_only: bool = False  # all agents' transitions: the context is encoded anyway
    gamma: float = 0.99
    lr: float = 5e-5
    lr_milestones: tuple[int, ...] = (40000, 80000)
    lr_gamma: float = 0.5
    grad_clip: float = 40.0
    batch_size: int = 8
    learn_len: int = 16
    learning_starts: int = 2048
    target_update_interval: int = 500
    updates_per_collect: int = 2
    collect_steps: int = 16
    # The defaults are the recipe that shipped: 300 updates fitting V alone, then 340 of the dueling
    # head alone, and stop. Past ~350 head updates success fell and requests rose in every run; training the
    # whole network collapsed within a few hundred updates (models/dcc_policy.md).
    total_updates: int = 640
    max_wall_s: float = 0.0
    checkpoint_interval_s: float = 240.0
    log_interval_s: float = 30.0
    num_threads: int = 2
    init_from: str | None = None  # checkpoint to start from (imitation weights)
    # First fit the state (V) head alone to the return for this many updates, with its own Adam at
    # value_fit_lr: the greedy policy is unchanged (the dueling argmax ignores V) while Q's level, which
    # imitation never trains, is fitted. At the fine-tune's lr (5e-5) V's bias would move by ~0.015 in 300
    # updates, far short of returns around -2..+3, and the level's TD errors would wash through the body.
    value_fit_updates: int = 300
    value_fit_lr: float = 3e-3
    # Then train the dueling head alone (the body frozen) for this many updates; the whole network after that.
    heads_only_updates: int = 340
    frontier_prob: float = 0.8  # as the imitation run that the shipped fine-tune started from
    # > 0: that share of episodes has a team beyond the curriculum's largest, uniform in (its largest team,
    # large_team_max] agents on its largest map (replay.max_agents must hold them). 0.3-0.5 moved
    # validation success by less than the spread between seeds (docs/experiments.md).
    large_team_prob: float = 0.0
    large_team_max: int = 32
    # > 0: that share of episodes restarts a recent failure shortly before it stalled (as ImitationConfig's), so
    # the return of escaping a deadlock is sampled more often than fresh episodes reach one. 0.3 hurt.
    hard_start_prob: float = 0.0
    # > 0: add this times the imitation loss (cross-entropy of Q / imitation_temperature on PIBT's one-step
    # labels of the visited states) to the TD loss, as DQfD does: the return adjusts the policy while the
    # expert's ranking keeps it from collapsing (a plain fine-tune lost 40 points of success in 500 updates).
    imitation_weight: float = 0.0
    imitation_temperature: float = 0.1
    # > 0: the imitation term is DQfD's large-margin loss with this margin instead of the cross-entropy. It is zero
    # wherever the expert's action already leads by the margin, so it leaves the return to set Q elsewhere.
    # At 0.2 it slowed the decline after the heads-only window but did not raise the window's best.
    imitation_margin: float = 0.0
    # The TD loss's factor (1 = the paper's loss). Anchored to the expert with factor 1, the TD loss (1-4, against
    # 0.1-0.3 for the imitation term) drove the gradient and lost the imitation's success after ~250 updates:
    # a small factor lets the return adjust the expert's ranking instead of replacing it.
    td_weight: float = 1.0
    ema_decay: float = 0.0  # > 0: keep an exponential moving average of the weights (exported with --weights ema)
    replay: ReplayConfig = field(default_factory=lambda: ReplayConfig(capacity=16384, burn_in=8))
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)


# Fields that are shares or rates in [0, 1], and counts or divisors that must be positive; every other
# number must be finite and >= 0 (no field of these configs takes a negative value).
_UNIT_INTERVAL = {"pass_rate", "beta", "beta_start", "beta_end", "ema_decay", "gamma", "lr_gamma", "pibt_share",
                  "lr_cut"}
TEACHERS = ("pibt", "plan", "shield")
_POSITIVE = {"num_envs", "batch_size", "seq_len", "chunk_len", "capacity", "dataset_capacity", "num_threads",
             "num_actors", "temperature", "imitation_temperature", "window", "size_step", "start_agents",
             "start_size", "max_agents", "max_size", "hidden_size", "learn_len", "horizon",
             "relabel_every", "time_limit_s", "max_plan_steps", "crowd_min_size", "crowd_max_size",
             "crowd_min_agents", "crowd_max_agents", "rescue_steps", "rescue_iterations", "rollback_patience",
             "probe_windows", "probe_every"}


def flag_name(path: str) -> str:
    """A field's command-line flag: ``curriculum.max_agents`` -> ``--curriculum-max-agents``."""
    return "--" + path.replace(".", "-").replace("_", "-")


def check(config: Any, prefix: str = "") -> None:
    """ValueError naming the command-line flag of the first out-of-range field of ``config`` (nested too)."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            check(value, prefix + f.name + ".")
            continue
        if isinstance(value, bool) or not isinstance(value, int | float):
            continue
        flag = flag_name(prefix + f.name)
        if not math.isfinite(value):
            raise ValueError(f"{flag} must be a finite number, got {value}")
        if (f.name.endswith("_prob") or f.name in _UNIT_INTERVAL) and not 0 <= value <= 1:
            raise ValueError(f"{flag} must be within [0, 1], got {value}")
        elif f.name in _POSITIVE and value <= 0:
            raise ValueError(f"{flag} must be positive, got {value}")
        elif value < 0:
            raise ValueError(f"{flag} must be >= 0, got {value}")
    teacher = getattr(config, "teacher", "pibt")
    if teacher not in TEACHERS:
        raise ValueError(f"--teacher must be one of {', '.join(TEACHERS)}, got {teacher!r}")
    _check_large_teams(config)
    _check_crowds(config)
    guard = getattr(config, "guard", None)
    if guard is not None and guard.val_every > 0:
        for entry in guard.val_sets.split(","):
            name, _, count = entry.partition(":")
            # Checkpoints are chosen on the validation sets only; the test sets are run once, for the shipped file.
            if "data/validation/" not in name.replace("\\", "/"):
                raise ValueError(f"--guard-val-sets must name files under data/validation, got {name!r}")
            if count and not count.isdigit():
                raise ValueError(f"--guard-val-sets must give FILE or FILE:N with a whole N, got {entry!r}")


def _check_crowds(config: Any) -> None:
    """ValueError unless the crowd ranges are ordered and the smallest crowd map can hold the largest crowd."""
    if getattr(config, "crowd_prob", 0.0) <= 0:
        return
    for low, high in (("crowd_min_size", "crowd_max_size"), ("crowd_min_agents", "crowd_max_agents")):
        if getattr(config, low) > getattr(config, high):
            raise ValueError(f"{flag_name(high)} must be >= {flag_name(low)} ({getattr(config, low)}), "
                             f"got {getattr(config, high)}")
    if 2 * config.crowd_max_agents > config.crowd_min_size ** 2 // 2:
        raise ValueError(f"--crowd-max-agents must leave half of a {config.crowd_min_size}x{config.crowd_min_size} "
                         f"map free for starts and goals, got {config.crowd_max_agents}")


def _check_large_teams(config: Any) -> None:
    """ValueError unless ``large_team_max`` exceeds the curriculum's largest team and fits the replay (if any)."""
    if getattr(config, "large_team_prob", 0.0) <= 0:
        return
    replay = getattr(config, "replay", None)  # imitation's dataset is sized for the large teams instead
    fits = replay is None or config.large_team_max <= replay.max_agents
    if not (config.curriculum.max_agents < config.large_team_max and fits):
        room = f" and fit --replay-max-agents ({replay.max_agents})" if replay is not None else ""
        raise ValueError(f"--large-team-max must exceed --curriculum-max-agents ({config.curriculum.max_agents})"
                         f"{room}, got {config.large_team_max}")


def to_dict(config: Any) -> dict[str, Any]:
    """Plain-dict form (nested dataclasses included) for checkpoints and logs."""
    return dataclasses.asdict(config)


def from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Inverse of ``to_dict``; unknown keys are a clear error, nested configs are rebuilt."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        default = getattr(cls(), key)
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            kwargs[key] = from_dict(type(default), value)
        elif isinstance(default, tuple) and isinstance(value, list):
            kwargs[key] = tuple(value)
        else:
            kwargs[key] = value
    return cls(**kwargs)

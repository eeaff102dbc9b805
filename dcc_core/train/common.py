"""What every trainer shares: the vectorised collector, the replayed-mask unroll, checkpoints and logs.

Only one place per concept: the collector is the actors' loop (Ape-X actors run it with one env), the
unroll is the learners' forward pass, and ``replay.py`` holds storage, chunking and n-step targets.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.nn.functional as F

from dcc_core.data.instances import Curriculum, CurriculumConfig, Setting, random_instance
from dcc_core.planning.expert import PIBTLabeler
from dcc_core.planning.teacher import PlanningTeacher, TeacherConfig
from dcc_core.policy.model import DCCNet
from dcc_core.policy.protocol import HIDDEN_SIZE
from dcc_core.train.replay import Chunk, EpisodeRecorder, SequenceBatch, last_action_onehot
from dcc_core.world.grid import NUM_ACTIONS, OBS_SHAPE
from dcc_core.world.mapf import MAPFWorld

# ---- the learner's forward pass over replayed windows -------------------------------------------------


@dataclass
class TensorBatch:
    """``SequenceBatch`` as torch tensors on the learner's device."""

    obs: torch.Tensor
    last_act: torch.Tensor
    positions: torch.Tensor
    requests: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    labels: torch.Tensor
    done: torch.Tensor
    valid: torch.Tensor
    learn: torch.Tensor
    start: torch.Tensor
    hidden0: torch.Tensor
    agent_mask: torch.Tensor
    weights: torch.Tensor
    burn_in: int


def to_tensors(batch: SequenceBatch, device: torch.device | str = "cpu") -> TensorBatch:
    kwargs = {f.name: getattr(batch, f.name) for f in dataclasses.fields(TensorBatch)}
    return TensorBatch(**{k: (torch.as_tensor(v, device=device) if isinstance(v, np.ndarray) else v)
                          for k, v in kwargs.items()})


def imitation_loss(q: torch.Tensor, labels: torch.Tensor, learned: torch.Tensor,
                   temperature: float, reduction: str = "mean") -> tuple[torch.Tensor, torch.Tensor]:
    """Cross-entropy of Q / temperature on the expert's labels over the learned (step, agent) entries that have
    one (label >= 0), and the mask it used; ``argmax Q`` is then the imitated action. ``reduction="none"``:
    one loss per entry of ``q[mask]``."""
    mask = learned & (labels >= 0)
    return F.cross_entropy(q[mask] / temperature, labels[mask], reduction=reduction), mask


def margin_loss(q: torch.Tensor, labels: torch.Tensor, learned: torch.Tensor,
                margin: float) -> tuple[torch.Tensor, torch.Tensor]:
    """DQfD's large-margin loss ``max_a [Q(a) + margin * (a != a_E)] - Q(a_E)`` (Hester et al. 2018), mean over
    the learned entries that have a label, and the mask it used: zero once the expert's action leads every
    other by ``margin``, so it keeps the expert's ranking without fixing Q's level or its other gaps."""
    mask = learned & (labels >= 0)
    qm, label = q[mask], labels[mask]
    bonus = torch.full_like(qm, margin).scatter(-1, label.unsqueeze(-1), 0.0)
    return ((qm + bonus).max(-1).values - qm.gather(-1, label.unsqueeze(-1)).squeeze(-1)).mean(), mask


def unroll(net: DCCNet, batch: TensorBatch, premessage: bool = False) -> Any:
    """Q values (B, W, n, 5) of every window step, with the actor's request masks replayed; with
    ``premessage``, also the Q head on the GRU output before the message rounds (what the decision causal
    unit compares), as a pair (q, q_pre).

    The encoder runs once over all real (step, agent) rows; the burn-in steps (the first ``burn_in``
    window positions) run without gradient, and an item's recurrent state is loaded from its stored
    hidden state at its own start position (shorter burn-in near an episode's start).
    """
    bsz, width, n = batch.valid.shape[0], batch.valid.shape[1], batch.agent_mask.shape[1]
    dtype = net.state.weight.dtype
    rows = batch.valid[:, :, None] & batch.agent_mask[:, None, :]  # (B, W, n)
    latent = torch.zeros(bsz, width, n, net.hidden_size + NUM_ACTIONS, dtype=dtype, device=rows.device)
    onehot = last_action_onehot(batch.last_act).to(dtype)
    split = batch.burn_in
    for lo, hi, grad in ((0, split, False), (split, width, True)):
        part = torch.zeros_like(rows)
        part[:, lo:hi] = rows[:, lo:hi]
        if not bool(part.any()):
            continue
        with torch.set_grad_enabled(grad and torch.is_grad_enabled()):
            enc = net.encode(batch.obs[part].to(dtype).reshape(-1, *OBS_SHAPE), onehot[part])
        latent = latent.index_put((part,), enc) if grad else latent.index_put((part,), enc.detach())
    hidden0 = batch.hidden0.reshape(bsz * n, -1).to(dtype)
    h = torch.zeros_like(hidden0)
    real = rows.reshape(bsz, width * n)
    qs, pre = [], []
    for w in range(width):
        with torch.set_grad_enabled(w >= split and torch.is_grad_enabled()):
            load = batch.start[:, w].repeat_interleave(n).unsqueeze(1)
            h = torch.where(load, hidden0, h)
            e = net.recurrent(latent[:, w].reshape(bsz * n, -1), h)
            e2 = net.communicate(e, batch.positions[:, w], batch.requests[:, w])
            keep = real[:, w * n:(w + 1) * n].reshape(bsz * n, 1)
            h = torch.where(keep, e2, h)
            qs.append(net.q_values(h).view(bsz, n, NUM_ACTIONS))
            if premessage:
                pre.append(net.q_values(e).view(bsz, n, NUM_ACTIONS))
        if w == split - 1:
            h = h.detach()
    if premessage:
        return torch.stack(qs, dim=1), torch.stack(pre, dim=1)
    return torch.stack(qs, dim=1)


# ---- the actors' loop ----------------------------------------------------------------------------------


@dataclass
class EpisodeStat:
    setting: Setting
    success: bool
    steps: int
    agent0_return: float
    hard_start: bool = False  # restarted a recent failure (``CollectorConfig.hard_start_prob``)
    expert_episode: bool = False  # driven by the planning teacher throughout (``CollectorConfig.expert_episode_prob``)


@dataclass
class _EnvSlot:
    world: MAPFWorld
    setting: Setting
    hidden: torch.Tensor
    recorder: EpisodeRecorder
    labeler: PIBTLabeler | PlanningTeacher | None
    agent0_return: float = 0.0
    expert_left: float = 0  # steps the planning teacher still drives (inf: a whole expert episode)
    expert_episode: bool = False
    hard_start: bool = False
    large_team: bool = False  # drawn beyond the curriculum (``CollectorConfig.large_team_prob``)
    history: list[np.ndarray] = field(default_factory=list)  # positions before each step


@dataclass
class CollectorConfig:
    num_envs: int
    chunk_len: int
    burn_in: int
    n_step: int
    comm_mode: str = "dcc"
    label_with_expert: bool = False
    explore_agent0_only: bool = False
    episode_limit: int | None = None  # None = the world's default (256 up to 40x40)
    frontier_prob: float = 0.0  # chance to draw among the newest quarter of unlocked settings
    report_to_curriculum: bool = True  # False for Ape-X actors: the driver owns the curriculum
    # Chance that a new episode restarts a recent failure (same map and goals) from ``hard_start_rewind``
    # steps before its agents last moved: more rollouts, and labels, from the states that end in deadlock.
    hard_start_prob: float = 0.0
    hard_start_rewind: int = 16
    hard_start_capacity: int = 64  # most recent failures, drawn uniformly (a restart that fails again is added again)
    stall_steps: int = 0  # > 0: the labeler's order for agents stalled that long (``PIBTLabeler``)
    # Chance that a new episode has a team beyond the curriculum's: uniform in (its largest team, large_team_max]
    # agents on its largest map. The test sets go to 64 agents, the curriculum stops at 16.
    large_team_prob: float = 0.0
    large_team_max: int = 32
    # "pibt": one-step PIBT with running priorities labels every step, and ``expert_prob`` is per step.
    # "plan": ``dcc_core.planning.teacher.PlanningTeacher`` (LaCAM plans from the learner's configuration); the teacher
    # drives whole windows of ``teacher.horizon`` steps with probability ``expert_prob`` each time it replans.
    teacher: str = "pibt"
    teacher_config: TeacherConfig = field(default_factory=TeacherConfig)
    expert_episode_prob: float = 0.0  # "plan": share of episodes the teacher drives from start to end
    # "plan": share of episodes that restart an earlier learner episode where the teacher's predicted finish time
    # rose most (MAPF-GPT-DDG's window), the teacher driving their first ``ddg_expert_steps`` steps.
    ddg_prob: float = 0.0
    ddg_expert_steps: int = 32
    # Chance that a new episode is a crowd: a small dense map (side uniform in crowd_sizes) with a team uniform in
    # crowd_agents, far more agent-agent interactions per CPU-second than 40x40 maps with few agents.
    crowd_prob: float = 0.0
    crowd_sizes: tuple[int, int] = (16, 24)
    crowd_agents: tuple[int, int] = (16, 64)


@dataclass
class Collector:
    """``num_envs`` episodes stepped together: one batched network call per step for all of them.

    Action choice per env step: the expert's joint action (DAgger's mixture: per step with probability
    ``expert_prob`` for the PIBT teacher, by windows for the planning teacher), else the network's greedy
    action with epsilon-random replacement (agent 0 only, or each agent). Visited states are labelled by the
    teacher when ``label_with_expert``: PIBT (with the swap technique) run alongside the rollout
    (``dcc_core.planning.expert.PIBTLabeler``), or the planning teacher (``dcc_core.planning.teacher.PlanningTeacher``).
    """

    config: CollectorConfig
    curriculum: Curriculum
    rng: np.random.Generator
    slots: list[_EnvSlot] = field(default_factory=list)
    env_steps: int = 0
    hard_starts: deque[tuple[Setting, np.ndarray, np.ndarray, np.ndarray]] = field(init=False)
    """(setting, grid, configuration, goals) of recent failures, oldest first; not saved in checkpoints."""

    ddg_starts: deque[tuple[Setting, np.ndarray, np.ndarray, np.ndarray]] = field(init=False)
    """(setting, grid, configuration, goals) at the start of learner episodes' worst windows, oldest first."""

    def __post_init__(self) -> None:
        self.hard_starts = deque(maxlen=self.config.hard_start_capacity)
        self.ddg_starts = deque(maxlen=self.config.hard_start_capacity)

    def _new_slot(self) -> _EnvSlot:
        if self.hard_starts and self.rng.random() < self.config.hard_start_prob:
            setting, grid, starts, goals = self.hard_starts[int(self.rng.integers(len(self.hard_starts)))]
            return self._slot(setting, grid, starts, goals, hard_start=True)
        if self.ddg_starts and self.rng.random() < self.config.ddg_prob:
            setting, grid, starts, goals = self.ddg_starts[int(self.rng.integers(len(self.ddg_starts)))]
            slot = self._slot(setting, grid, starts, goals, hard_start=True)
            slot.expert_left = self.config.ddg_expert_steps
            return slot
        settings = self.curriculum.settings
        if self.config.crowd_prob > 0 and self.rng.random() < self.config.crowd_prob:
            return self._crowd_slot()
        if self.config.large_team_prob > 0 and self.rng.random() < self.config.large_team_prob:
            agents = int(self.rng.integers(max(a for a, _ in settings) + 1, self.config.large_team_max + 1))
            size = max(s for _, s in settings)
            return self._slot((agents, size), *random_instance(self.rng, size, agents), large_team=True)
        if self.config.frontier_prob > 0 and self.rng.random() < self.config.frontier_prob:
            # Unlock order is the list order, so the tail is the curriculum's frontier.
            newest = settings[-max(1, len(settings) // 4):]
            setting = newest[int(self.rng.integers(len(newest)))]
        else:
            setting = self.curriculum.sample(self.rng)
        agents, size = setting
        slot = self._slot(setting, *random_instance(self.rng, size, agents))
        if self.config.teacher == "plan" and self.rng.random() < self.config.expert_episode_prob:
            slot.expert_left, slot.expert_episode = float("inf"), True
        return slot

    def _slot(self, setting: Setting, grid: np.ndarray, starts: np.ndarray, goals: np.ndarray,
              hard_start: bool = False, large_team: bool = False) -> _EnvSlot:
        world = MAPFWorld(grid, starts, goals, max_steps=self.config.episode_limit)
        # PIBT run alongside the rollout (its running priorities break oscillations): the DAgger labeler.
        labeler: PIBTLabeler | PlanningTeacher | None = None
        if self.config.label_with_expert and self.config.teacher == "plan":
            labeler = PlanningTeacher(grid, goals, dist=world.goal_distances, config=self.config.teacher_config,
                                      seed=int(self.rng.integers(2**31)))
        elif self.config.label_with_expert:
            labeler = PIBTLabeler(grid, goals, dist=world.goal_distances, seed=int(self.rng.integers(2**31)),
                                  stall_steps=self.config.stall_steps)
        return _EnvSlot(world, setting, torch.zeros(world.num_agents, HIDDEN_SIZE),
                        EpisodeRecorder(self.config.chunk_len, self.config.burn_in, self.config.n_step), labeler,
                        hard_start=hard_start, large_team=large_team)

    def _crowd_slot(self) -> _EnvSlot:
        """A crowd episode (``crowd_prob``); the team shrinks until the drawn map has room for it."""
        (lo_size, hi_size), (lo_agents, hi_agents) = self.config.crowd_sizes, self.config.crowd_agents
        size = int(self.rng.integers(lo_size, hi_size + 1))
        agents = int(self.rng.integers(lo_agents, hi_agents + 1))
        while True:
            try:
                instance = random_instance(self.rng, size, agents)
                break
            except ValueError:  # a dense draw on a small map: fewer agents rather than a failed episode
                if agents <= 1:
                    raise
                agents = max(1, agents * 3 // 4)
        # Not a curriculum setting: the curriculum's pass rates stay those of its own draws.
        return self._slot((agents, size), *instance, large_team=True)

    def _label(self, s: _EnvSlot, b: int, q: torch.Tensor) -> np.ndarray | None:
        """This step's labels for slot ``s`` (index ``b`` of the batched Q values ``q``); None: no labeler."""
        return None if s.labeler is None else s.labeler(s.world.positions)

    def _keep_hard_start(self, s: _EnvSlot) -> None:
        """Remember a failed episode's configuration ``hard_start_rewind`` steps before its last move."""
        history = s.history
        last_move = next((t for t in range(len(history) - 1, 0, -1)
                          if not np.array_equal(history[t], history[t - 1])), 0)
        start = history[max(0, last_move - self.config.hard_start_rewind)]
        self.hard_starts.append((s.setting, s.world.grid, start, s.world.goals))  # the oldest drops out

    def _expert_acts(self, s: _EnvSlot, labels: np.ndarray | None, expert_prob: float) -> bool:
        """Whether the teacher's labels are this step's actions (DAgger's mixture)."""
        if labels is None:
            return False
        if not isinstance(s.labeler, PlanningTeacher):
            return bool(self.rng.random() < expert_prob)
        if s.expert_left <= 0 and s.labeler.replanned and self.rng.random() < expert_prob:
            s.expert_left = self.config.teacher_config.horizon  # one window of the fresh plan
        if s.expert_left > 0 and bool((labels >= 0).all()):
            s.expert_left -= 1
            return True
        return False

    def _keep_ddg_start(self, s: _EnvSlot) -> None:
        """Remember where a learner episode's predicted finish time rose most (the teacher's makespans)."""
        if not isinstance(s.labeler, PlanningTeacher) or s.expert_episode:
            return
        window = s.labeler.worst_window()
        if window is not None and window < len(s.history):
            self.ddg_starts.append((s.setting, s.world.grid, s.history[window], s.world.goals))

    @torch.no_grad()
    def step(self, net: DCCNet, expert_prob: float = 0.0, epsilons: np.ndarray | float = 0.0
             ) -> tuple[list[Chunk], list[EpisodeStat]]:
        """Advance every env one step; return the finished chunks and episodes."""
        while len(self.slots) < self.config.num_envs:
            self.slots.append(self._new_slot())
        num_envs = len(self.slots)
        eps = np.broadcast_to(np.asarray(epsilons, dtype=np.float64), (num_envs,))
        n = max(s.world.num_agents for s in self.slots)
        obs = np.zeros((num_envs, n, *OBS_SHAPE), bool)
        onehot = np.zeros((num_envs, n, NUM_ACTIONS), np.float32)
        positions = np.zeros((num_envs, n, 2), np.int64)
        hidden = torch.zeros(num_envs, n, net.hidden_size)
        agent_mask = np.zeros((num_envs, n), bool)
        for b, s in enumerate(self.slots):
            k = s.world.num_agents
            obs[b, :k], onehot[b, :k] = s.world.observe()
            positions[b, :k] = s.world.positions
            hidden[b, :k] = s.hidden
            agent_mask[b, :k] = True
        # Padding agents sit far away so that they are nobody's FOV neighbour.
        positions[~agent_mask] = -1000
        q, hidden_next, requests = net.forward_batch(
            torch.from_numpy(obs), torch.from_numpy(onehot), torch.from_numpy(positions), hidden,
            torch.from_numpy(agent_mask), None, self.config.comm_mode)
        greedy = q.argmax(-1).numpy()
        requests_np = requests.numpy()
        chunks: list[Chunk] = []
        stats: list[EpisodeStat] = []
        for b, s in enumerate(self.slots):
            world, k = s.world, s.world.num_agents
            labels = self._label(s, b, q)
            if self._expert_acts(s, labels, expert_prob):
                actions = labels.copy()
            else:
                actions = greedy[b, :k].copy()
                explore = self.rng.random(1 if self.config.explore_agent0_only else k) < eps[b]
                actions[:explore.size][explore] = self.rng.integers(NUM_ACTIONS, size=int(explore.sum()))
            last_act = world.last_actions.copy()
            before = world.positions.copy()
            if self.config.hard_start_prob > 0 or self.config.ddg_prob > 0:
                s.history.append(before)
            result = world.step(actions)
            self.env_steps += 1
            s.agent0_return += float(result.rewards[0])
            chunks += s.recorder.add(obs[b, :k], last_act, before, s.hidden.numpy(), requests_np[b, :k, :k],
                                     actions, result.rewards, result.done, labels)
            s.hidden = hidden_next[b, :k].clone()
            if result.done or world.t >= world.max_steps:
                chunks += s.recorder.finish()
                stats.append(EpisodeStat(s.setting, bool(result.done), world.t, s.agent0_return, s.hard_start,
                                         s.expert_episode))
                if self.config.hard_start_prob > 0 and not result.done:
                    s.history.append(world.positions.copy())
                    self._keep_hard_start(s)
                if self.config.ddg_prob > 0:
                    self._keep_ddg_start(s)
                # A restarted failure is not a draw of its setting: it would bias the curriculum's pass rate.
                # A large team's setting is not one of the curriculum's, an expert episode not the learner's.
                if self.config.report_to_curriculum and not (s.hard_start or s.large_team or s.expert_episode):
                    self.curriculum.report(s.setting, bool(result.done))
                self.slots[b] = self._new_slot()
        return chunks, stats


# ---- run bookkeeping -----------------------------------------------------------------------------------


def rng_state(rng: np.random.Generator) -> dict[str, Any]:
    return {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()}


def set_rng_state(rng: np.random.Generator, state: dict[str, Any]) -> None:
    rng.bit_generator.state = state["numpy"]
    torch.set_rng_state(state["torch"])


def save_atomic(obj: Any, path: Path) -> None:
    """torch.save through a temporary file so an interrupted write never leaves a broken checkpoint."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)


def load_checkpoint(path: Path | str) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:  # noqa: BLE001 - any unpickling failure means a bad file
        raise ValueError(f"cannot read checkpoint {path}: {error}") from error
    if not isinstance(state, dict) or "model" not in state:
        raise ValueError(f"{path} is not a dcc-train checkpoint (no 'model' entry)")
    return state


def compact_model_state(net: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


class RunLogger:
    """TensorBoard scalars plus a one-line progress report every ``interval_s`` seconds."""

    def __init__(self, run_dir: Path, interval_s: float, enabled_tensorboard: bool = True,
                 start_updates: int = 0) -> None:
        self.interval_s = interval_s
        self.last = time.monotonic()
        self.last_updates = start_updates  # a resumed run's rate counts from where it resumed
        self.writer = None
        if enabled_tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self.writer = SummaryWriter(str(run_dir / "tb"))
            except ImportError:  # tensorboard missing: keep the text log only
                self.writer = None

    def scalars(self, step: int, values: dict[str, float]) -> None:
        if self.writer is not None:
            for key, value in values.items():
                self.writer.add_scalar(key, value, step)

    def due(self) -> bool:
        return time.monotonic() - self.last >= self.interval_s

    def progress(self, updates: int, line: str) -> None:
        now = time.monotonic()
        rate = (updates - self.last_updates) / max(now - self.last, 1e-9)
        self.last, self.last_updates = now, updates
        print(f"{time.strftime('%H:%M:%S')} updates {updates} ({rate:.2f}/s) {line}", flush=True)
        if self.writer is not None:
            self.writer.add_scalar("perf/updates_per_s", rate, updates)
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


@dataclass
class Counters:
    """What an in-process run has done so far (saved in its checkpoints, beside the update count)."""

    env_steps: int = 0
    episodes: int = 0
    wall_s: float = 0.0  # training time over all sittings
    hard_starts: int = 0  # episodes that restarted a failure (``CollectorConfig.hard_start_prob``)
    hard_starts_solved: int = 0

    def count(self, env_steps: int, stats: list[EpisodeStat]) -> list[tuple[bool, int]]:
        """Add one collector step; return (success, steps) of its fresh episodes for the progress line (a
        restarted failure is harder than a fresh episode, so it is left out of that success rate)."""
        self.env_steps += env_steps
        self.episodes += len(stats)
        self.hard_starts += sum(st.hard_start for st in stats)
        self.hard_starts_solved += sum(st.hard_start and st.success for st in stats)
        return [(st.success, st.steps) for st in stats if not (st.hard_start or st.expert_episode)]

    def restarts(self) -> str:
        """The progress line's restarted failures and how many were solved; empty when none were drawn."""
        if not self.hard_starts:
            return ""
        return f" restarts {self.hard_starts} ({self.hard_starts_solved / self.hard_starts:.0%} solved)"


class LoopConfig(Protocol):
    """The loop's part of ``ImitationConfig`` and ``FinetuneConfig``."""

    total_updates: int
    max_wall_s: float
    collect_steps: int
    learning_starts: int
    updates_per_collect: int
    checkpoint_interval_s: float
    log_interval_s: float


class LoopTrainer(Protocol):
    """What ``train_loop`` drives: an in-process trainer (DAgger imitation, Q-learning fine-tuning)."""

    tag: str  # TensorBoard prefix of the update metrics
    counters: Counters
    curriculum: Curriculum
    recent: list[tuple[bool, int]]  # (success, steps) of the episodes since the last progress line

    @property
    def updates(self) -> int: ...
    def buffer_size(self) -> int: ...
    def collect(self, steps: int) -> None: ...
    def update(self) -> dict[str, float]: ...
    def progress(self, metrics: dict[str, float]) -> str: ...
    def save(self, path: Path) -> None: ...


def train_loop(trainer: LoopTrainer, config: LoopConfig, run_dir: Path) -> None:
    """Collect, then ``updates_per_collect`` updates once the buffer holds ``learning_starts`` steps; log,
    checkpoint to ``run_dir/checkpoint.pt`` every ``checkpoint_interval_s`` and on the way out (Ctrl-C,
    SIGINT, SIGTERM included), until ``total_updates`` or ``max_wall_s`` of this sitting."""
    c = config
    logger = RunLogger(run_dir, c.log_interval_s, start_updates=trainer.updates)
    started = last_ckpt = time.monotonic()
    wall0 = trainer.counters.wall_s
    losses: list[float] = []
    metrics: dict[str, float] = {}
    try:
        while trainer.updates < c.total_updates:
            if c.max_wall_s > 0 and time.monotonic() - started >= c.max_wall_s:
                break
            trainer.collect(c.collect_steps)
            if trainer.buffer_size() < c.learning_starts:
                continue
            for _ in range(c.updates_per_collect):
                metrics = trainer.update()
                losses.append(metrics["loss"])
            trainer.counters.wall_s = wall0 + time.monotonic() - started
            u = trainer.updates
            logger.scalars(u, {f"{trainer.tag}/{k}": v for k, v in metrics.items()})
            if logger.due():
                outcomes = np.array(trainer.recent, dtype=np.float64).reshape(-1, 2)
                succ, steps = outcomes.mean(0) if len(outcomes) else (float("nan"), float("nan"))
                size = trainer.buffer_size()
                logger.scalars(u, {"episodes/success": succ, "episodes/steps": steps, "buffer/size": size})
                logger.progress(u, f"loss {np.mean(losses):.4f} {trainer.progress(metrics)} "
                                   f"episodes {trainer.counters.episodes} success {succ:.2f} steps {steps:.0f} "
                                   f"buffer {size} env_steps {trainer.counters.env_steps} "
                                   f"curriculum: {frontier(trainer.curriculum)}")
                losses.clear()
                trainer.recent.clear()
            if time.monotonic() - last_ckpt >= c.checkpoint_interval_s:
                trainer.save(run_dir / "checkpoint.pt")
                last_ckpt = time.monotonic()
    finally:  # also on Ctrl-C / SIGINT / SIGTERM: the work since the last periodic checkpoint is kept
        trainer.counters.wall_s = wall0 + time.monotonic() - started
        trainer.save(run_dir / "checkpoint.pt")
        logger.close()


def retune_curriculum(curriculum: Curriculum, config: CurriculumConfig) -> Curriculum:
    """The saved curriculum's unlocked settings and recent results under a (possibly changed) config.

    Lets a resumed run change the window or pass rate (given as flags) without losing what was unlocked.
    """
    history = {s: deque(results, maxlen=config.window) for s, results in curriculum.history.items()}
    return Curriculum(config=config, settings=list(curriculum.settings), history=history)


def frontier(curriculum: Curriculum) -> str:
    """The hardest unlocked settings, for the progress line."""
    max_agents = max(a for a, _ in curriculum.settings)
    max_size = max(s for _, s in curriculum.settings)
    return f"{len(curriculum.settings)} settings, max agents {max_agents}, max size {max_size}"


class WeightAverage:
    """Exponential moving average of a network's weights (``decay`` per update), kept beside the trained
    ones and saved as the checkpoint's ``ema_model``: greedy rollouts of nearby checkpoints swing by ~20
    points of success, an average over the last few hundred updates is steadier than any one of them."""

    def __init__(self, net: torch.nn.Module, decay: float) -> None:
        self.decay = decay
        self.weights = {k: v.detach().clone() for k, v in net.state_dict().items()}

    @torch.no_grad()
    def update(self, net: torch.nn.Module) -> None:
        for k, v in net.state_dict().items():
            self.weights[k].lerp_(v, 1.0 - self.decay)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {k: v.clone() for k, v in self.weights.items()}

    def load(self, state: dict[str, Any]) -> None:
        """From a checkpoint: its average if it has one, else its trained weights (the average starts there)."""
        source = state.get("ema_model", state["model"])
        self.weights = {k: v.detach().clone().float() for k, v in source.items()}

"""Guard rails of a training run: validation with rollback, a probe of flipped actions, off-goal accuracy.

A run that makes the policy worse while its training accuracy stays high is caught here, not afterwards:

- every ``val_every`` updates (and at the start) the network's success on the validation sets (``data/validation``
  only, unshielded, ``dcc_core.train.quick_eval``) is recorded; when it has fallen below the best by more than
  ``rollback_se`` standard errors of the difference ``rollback_patience`` times in a row, the weights and the
  optimizer go back to the best validation's and the learning rate is multiplied by ``lr_cut``;
- a fixed probe set of states (windows drawn once, at the first update) is re-run every ``probe_every`` updates:
  the share of its off-goal agents whose greedy action differs from the start's is how far the policy has moved;
- accuracy is measured over off-goal agents as well as all, since agents on their goals (most entries) only stay.

Its whole state (history, best weights, rate factor, probe) goes into the run's checkpoint, so a resumed run keeps
its history; the scalars go to the run's TensorBoard folder.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dcc_core.policy.model import DCCNet
from dcc_core.train.common import TensorBatch, to_tensors, unroll
from dcc_core.train.config import GuardConfig
from dcc_core.train.replay import SequenceBatch, pack_obs, unpack_obs

Evaluator = Callable[[DCCNet], dict[str, dict[str, float]]]


def off_goal(obs: torch.Tensor) -> torch.Tensor:
    """(..., 6, 9, 9) observations -> (...) bool: the agent is off its goal. On its goal no move from its own cell
    lowers the distance, so the heuristic channels 2-5 are all zero at the centre; off it one of them is set."""
    return obs[..., 2:6, 4, 4].bool().any(-1)


def accuracies(q: torch.Tensor, batch: TensorBatch) -> dict[str, float]:
    """Accuracy over all labelled learned entries and over the off-goal ones, and the share of entries off goal."""
    labelled = batch.learn[:, :, None] & batch.agent_mask[:, None, :] & (batch.labels >= 0)
    away = labelled & off_goal(batch.obs)
    right = q.argmax(-1) == batch.labels
    out = {"accuracy": float(right[labelled].float().mean()) if labelled.any() else float("nan"),
           "accuracy_off_goal": float(right[away].float().mean()) if away.any() else float("nan"),
           "off_goal_share": float(away.sum() / max(1, int(labelled.sum())))}
    return out


def standard_error(results: dict[str, dict[str, float]]) -> float:
    """Standard error of the case-weighted mean success over several sets (binomial per set)."""
    total = sum(r["cases"] for r in results.values())
    var = sum(r["cases"] * r["success"] * (1.0 - r["success"]) for r in results.values())
    return math.sqrt(var) / max(1, total)


def set_cases(results: dict[str, dict[str, float]]) -> dict[str, int]:
    """Which validation cases a score is over: each set's name and its case count."""
    return {name: int(r["cases"]) for name, r in results.items()}


def score(results: dict[str, dict[str, float]]) -> float:
    """The case-weighted mean success over the validation sets."""
    total = sum(r["cases"] for r in results.values())
    return sum(r["cases"] * r["success"] for r in results.values()) / max(1, total)


# Probe fields stored narrow (a probe is a few MB wide); unpacking restores the batch's own dtypes.
_NARROW = {"hidden0": np.float16, "positions": np.int16, "last_act": np.int8, "actions": np.int8, "labels": np.int8}
_WIDE = {"hidden0": np.float32, "positions": np.int64, "last_act": np.int64, "actions": np.int64, "labels": np.int64}


def _pack(batch: SequenceBatch) -> dict[str, Any]:
    state = dict(vars(batch))
    state["obs"] = pack_obs(batch.obs)
    for key, dtype in _NARROW.items():
        state[key] = state[key].astype(dtype)
    return state


def _unpack(state: dict[str, Any]) -> SequenceBatch:
    fields = dict(state)
    fields["obs"] = unpack_obs(fields["obs"])
    for key, dtype in _WIDE.items():
        fields[key] = np.asarray(fields[key]).astype(dtype)
    return SequenceBatch(**fields)


class Guard:
    """The guard rails' state along a run (module docstring); ``after_update`` is called after every update."""

    def __init__(self, config: GuardConfig, evaluator: Evaluator | None = None,
                 run_dir: Path | None = None) -> None:
        self.config = config
        self.evaluator = evaluator
        self.history: list[dict[str, Any]] = []  # one record per validation (and per rollback)
        self.best: dict[str, Any] | None = None
        self.best_state: dict[str, Any] | None = None  # model (and optimizer) at the best validation
        self.drops = 0  # validations in a row below the best by more than rollback_se
        self.lr_scale = 1.0
        self.rollbacks = 0
        self.probes: list[SequenceBatch] = []
        self.probe_start: list[torch.Tensor] = []  # greedy actions on the probes at the start
        self.last_flip = float("nan")
        self.writer = None
        if run_dir is not None:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self.writer = SummaryWriter(str(Path(run_dir) / "tb"), filename_suffix=".guard")
            except ImportError:
                self.writer = None

    # ---- probe --------------------------------------------------------------------------------
    @torch.no_grad()
    def _greedy(self, net: DCCNet, probe: SequenceBatch) -> torch.Tensor:
        was_training = net.training
        net.eval()
        tb = to_tensors(probe)
        greedy = unroll(net, tb).argmax(-1)
        net.train(was_training)
        return greedy

    def set_probes(self, net: DCCNet, probes: list[SequenceBatch]) -> None:
        """Fix the probe windows and their greedy actions under ``net`` (the run's starting weights)."""
        self.probes = probes
        self.probe_start = [self._greedy(net, p) for p in probes]

    @torch.no_grad()
    def flip_share(self, net: DCCNet) -> float:
        """Share of the probes' off-goal learned entries whose greedy action changed since the start."""
        flipped = total = 0
        for probe, start in zip(self.probes, self.probe_start, strict=True):
            tb = to_tensors(probe)
            away = tb.learn[:, :, None] & tb.agent_mask[:, None, :] & off_goal(tb.obs)
            flipped += int((self._greedy(net, probe) != start)[away].sum())
            total += int(away.sum())
        self.last_flip = flipped / total if total else float("nan")
        return self.last_flip

    # ---- validation and rollback ----------------------------------------------------------------
    def due(self, updates: int) -> bool:
        return self.config.val_every > 0 and (not self.history or updates % self.config.val_every == 0)

    def validate(self, updates: int, net: DCCNet, optimizer: torch.optim.Optimizer, lr: float) -> dict[str, Any]:
        """Validate ``net``; keep it when best; roll back when it fell twice (module docstring). Returns the record."""
        assert self.evaluator is not None, "validation needs an evaluator"
        results = self.evaluator(net)
        record: dict[str, Any] = {"updates": updates, "score": score(results), "se": standard_error(results),
                                  "lr": lr, "flip_share": self.last_flip, "sets": results, "event": "validated"}
        # A score is comparable only with one over the same cases: a run resumed with other sets starts anew.
        cases = set_cases(results)
        same_sets = self.best is not None and self.best.get("cases") == cases
        if not same_sets or record["score"] > self.best["score"]:
            self.best = {"updates": updates, "score": record["score"], "se": record["se"], "cases": cases}
            self.best_state = {"model": copy.deepcopy(net.state_dict()),
                               "optimizer": copy.deepcopy(optimizer.state_dict())}
            self.drops = 0
            record["event"] = "best"
        else:
            gap = self.best["score"] - record["score"]
            limit = self.config.rollback_se * math.hypot(self.best["se"], record["se"])
            self.drops = self.drops + 1 if gap > limit else 0
            if self.drops >= self.config.rollback_patience:
                self.rollback(net, optimizer)
                record["event"] = f"rollback to {self.best['updates']}"
        record["lr_scale"] = self.lr_scale
        self.history.append(record)
        self._log(record)
        return record

    def rollback(self, net: DCCNet, optimizer: torch.optim.Optimizer) -> None:
        """Back to the best validation's weights (and optimizer, when kept), with the rate cut by ``lr_cut``."""
        assert self.best_state is not None
        net.load_state_dict(self.best_state["model"])
        if "optimizer" in self.best_state:
            optimizer.load_state_dict(self.best_state["optimizer"])
        self.lr_scale *= self.config.lr_cut
        self.rollbacks += 1
        self.drops = 0

    def _log(self, record: dict[str, Any]) -> None:
        if self.writer is None:
            return
        u = record["updates"]
        for name, r in record["sets"].items():
            tag = name.removesuffix(".pth.gz")
            for key in ("success", "avg_steps", "avg_comm"):
                self.writer.add_scalar(f"val/{tag}/{key}", r[key], u)
        self.writer.add_scalar("val/score", record["score"], u)
        self.writer.add_scalar("guard/lr_scale", self.lr_scale, u)
        self.writer.add_scalar("guard/rollbacks", self.rollbacks, u)
        self.writer.flush()

    def scalars(self, updates: int, values: dict[str, float]) -> None:
        if self.writer is not None:
            for key, value in values.items():
                self.writer.add_scalar(key, value, updates)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()

    # ---- checkpoints ----------------------------------------------------------------------------
    def state_dict(self, with_optimizer: bool = True) -> dict[str, Any]:
        best_state = self.best_state
        if best_state is not None and not with_optimizer:
            # The compact form: no optimizer, and the rollback target in half precision (its rounding, ~1e-3
            # relative, is far below what a rollback undoes), so the file stays about one model's size.
            best_state = {"model": {k: v.half() if v.is_floating_point() else v
                                    for k, v in best_state["model"].items()}}
        return {"history": self.history, "best": self.best, "best_state": best_state, "drops": self.drops,
                "lr_scale": self.lr_scale, "rollbacks": self.rollbacks,
                "probes": [_pack(p) for p in self.probes], "probe_start": self.probe_start,
                "last_flip": self.last_flip}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.history = list(state.get("history", []))
        self.best = state.get("best")
        self.best_state = state.get("best_state")
        if self.best_state is not None:
            model = self.best_state["model"]
            self.best_state = {**self.best_state, "model": {k: v.float() if v.is_floating_point() else v
                                                            for k, v in model.items()}}
        self.drops = int(state.get("drops", 0))
        self.lr_scale = float(state.get("lr_scale", 1.0))
        self.rollbacks = int(state.get("rollbacks", 0))
        self.probes = [_unpack(p) for p in state.get("probes", [])]
        self.probe_start = list(state.get("probe_start", []))
        self.last_flip = float(state.get("last_flip", float("nan")))


def parse_val_sets(config: GuardConfig) -> list[tuple[Path, int]]:
    """``FILE`` or ``FILE:N`` entries of ``val_sets``: each file and how many of its first cases to run (0: all)."""
    out = []
    for entry in config.val_sets.split(","):
        name, _, count = entry.partition(":")
        if count and not count.isdigit():
            raise ValueError(f"--guard-val-sets: the case count of {entry!r} must be a whole number")
        out.append((Path(name), int(count) if count else config.val_cases))
    return out


def validation_evaluator(config: GuardConfig, comm_mode: str = "dcc") -> Evaluator:
    """``net -> {set file name: quick_eval result}`` over ``config.val_sets`` (first ``val_cases`` of each)."""
    from dcc_core.data import testsets
    from dcc_core.train.quick_eval import evaluate_net

    sets = []
    for path, count in parse_val_sets(config):
        if not path.is_file():
            raise ValueError(f"--guard-val-sets: no such file {path}")
        cases = testsets.load(path)
        sets.append((path.name, cases[:count] if count > 0 else cases))

    def evaluate(net: DCCNet) -> dict[str, dict[str, float]]:
        was_training = net.training
        out = {name: evaluate_net(net, cases, comm_mode) for name, cases in sets}
        net.train(was_training)
        return out

    return evaluate


def summary(record: dict[str, Any]) -> str:
    """One line for the progress log."""
    sets = " ".join(f"{name.split('_')[1]} {r['success']:.3f}" for name, r in record["sets"].items())
    return (f"validation at {record['updates']}: {sets} score {record['score']:.3f} +- {record['se']:.3f} "
            f"({record['event']}, lr x{record['lr_scale']:g})")


def mean_or_nan(values: list[float]) -> float:
    return float(np.mean(values)) if values else float("nan")

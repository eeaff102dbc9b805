"""The paper's Q-learning update, shared by the in-process fine-tuning and the Ape-X learner.

Independent Q-learning with one shared network: for every learned (step, agent), the n-step target
``sum_k gamma^k r + gamma^n max_a Q_target(s_{t+n}, a)`` (target network refreshed every
``target_update_interval`` updates), MSE loss weighted by the replay's importance weights, Adam with the
learning rate halved at the milestones, gradient-norm clip. Both networks unroll the same window with the
request masks the actor used. New priorities are each learned step's largest |TD| over its learned agents.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch

from dcc_core.policy.model import DCCNet
from dcc_core.train.common import TensorBatch, imitation_loss, margin_loss, to_tensors, unroll
from dcc_core.train.replay import SequenceBatch, nstep_targets


class QLearner:
    def __init__(self, net: DCCNet, gamma: float, n_step: int, lr: float, lr_milestones: tuple[int, ...],
                 lr_gamma: float, grad_clip: float, target_update_interval: int, learn_agent0_only: bool,
                 device: torch.device | str = "cpu", *, value_fit_updates: int = 0, value_fit_lr: float = 3e-3,
                 heads_only_updates: int = 0, imitation_weight: float = 0.0, imitation_temperature: float = 0.1,
                 imitation_margin: float = 0.0, td_weight: float = 1.0) -> None:
        self.device = torch.device(device)
        self.net = net.to(self.device)
        self.target = copy.deepcopy(self.net).eval()
        for p in self.target.parameters():
            p.requires_grad_(False)
        self.gamma, self.n_step, self.grad_clip = gamma, n_step, grad_clip
        self.target_update_interval = target_update_interval
        self.learn_agent0_only = learn_agent0_only
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=lr)
        self.scheduler = torch.optim.lr_scheduler.MultiStepLR(self.optimizer, list(lr_milestones), lr_gamma)
        self.updates = 0
        # The first value_fit_updates fit only the state (V) head (its own Adam at value_fit_lr; the target's
        # V follows every update), the next heads_only_updates only the dueling head (FinetuneConfig says why).
        self.value_fit_updates, self.value_fit_lr = value_fit_updates, value_fit_lr
        self.heads_only_updates = heads_only_updates
        self._value_optimizer: torch.optim.Adam | None = None
        self.imitation_weight = imitation_weight  # > 0: DQfD-style expert term added to the TD loss
        self.imitation_temperature = imitation_temperature
        self.imitation_margin = imitation_margin  # > 0: that term is DQfD's large-margin loss, not the cross-entropy
        self.td_weight = td_weight  # the TD loss's factor (the paper's loss is TD alone, factor 1)

    def td_errors(self, tb: TensorBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """TD errors (B, W, n), the mask of learned (step, agent) entries, and the online Q (B, W, n, 5)."""
        q = unroll(self.net, tb)
        with torch.no_grad():
            next_value = unroll(self.target, tb).max(-1).values
            target = nstep_targets(tb.rewards, tb.done, next_value, self.gamma, self.n_step)
        q_taken = q.gather(-1, tb.actions.clamp(min=0).unsqueeze(-1)).squeeze(-1)
        mask = tb.learn[:, :, None] & tb.agent_mask[:, None, :]
        if self.learn_agent0_only:
            mask = mask & (torch.arange(mask.shape[2], device=mask.device) == 0)
        return target - q_taken, mask, q

    def update(self, batch: SequenceBatch) -> tuple[dict[str, float], np.ndarray, np.ndarray]:
        """One gradient step; returns metrics and (priority slots, |TD|) for the replay."""
        self.net.train()
        value_fit = self.updates < self.value_fit_updates
        heads_only = not value_fit and self.updates < self.value_fit_updates + self.heads_only_updates
        trained = ("state.",) if value_fit else ("adv.", "state.") if heads_only else None
        for name, p in self.net.named_parameters():
            p.requires_grad_(trained is None or name.startswith(trained))  # no backward through a frozen body
        tb = to_tensors(batch, self.device)
        td, mask, q = self.td_errors(tb)
        maskf = mask.to(td.dtype)
        weights = tb.weights[:, None, None]
        td_loss = (weights * td.pow(2) * maskf).sum() / maskf.sum().clamp(min=1.0)
        loss = self.td_weight * td_loss
        imitation = torch.zeros(())
        if self.imitation_weight > 0 and bool((mask & (tb.labels >= 0)).any()):
            if self.imitation_margin > 0:
                imitation, _ = margin_loss(q, tb.labels, mask, self.imitation_margin)
            else:
                imitation, _ = imitation_loss(q, tb.labels, mask, self.imitation_temperature)
            loss = loss + self.imitation_weight * imitation
        self.optimizer.zero_grad(set_to_none=True)
        if value_fit:
            td_loss.backward()  # the imitation loss does not depend on V
            grad_norm = self._fit_value()
        else:
            loss.backward()  # Adam skips the frozen parameters: they have no gradient
            grad_norm = torch.nn.utils.clip_grad_norm_(self.net.parameters(), self.grad_clip)
            self.optimizer.step()
            self.scheduler.step()
        self.updates += 1
        if self.updates % self.target_update_interval == 0:
            self.sync_target()
        learn_len = batch.index.shape[1]
        window = slice(batch.burn_in, batch.burn_in + learn_len)
        td_abs = (td.detach().abs() * maskf).amax(-1)[:, window].cpu().numpy()
        metrics = {"loss": float(loss.detach()), "td_loss": float(td_loss.detach()),
                   "imitation_loss": float(imitation.detach()), "grad_norm": float(grad_norm),
                   "td_abs": float(td_abs[batch.index >= 0].mean()) if (batch.index >= 0).any() else 0.0,
                   "lr": self.optimizer.param_groups[0]["lr"]}
        return metrics, batch.index, td_abs

    def _fit_value(self) -> torch.Tensor:
        """One step of the state head alone; the target's state head follows it at once."""
        grad_norm = torch.nn.utils.clip_grad_norm_(self.net.state.parameters(), self.grad_clip)
        optimizer = self._value_adam()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        self.target.state.load_state_dict(self.net.state.state_dict())
        return grad_norm

    def _value_adam(self) -> torch.optim.Adam:
        """The value fit's own Adam, made on first use (most runs never fit V alone)."""
        if self._value_optimizer is None:
            self._value_optimizer = torch.optim.Adam(self.net.state.parameters(), lr=self.value_fit_lr)
        return self._value_optimizer

    def sync_target(self) -> None:
        self.target.load_state_dict(self.net.state_dict())

    def state_dict(self, with_target: bool = True) -> dict[str, Any]:
        state = {"model": self.net.state_dict(), "optimizer": self.optimizer.state_dict(),
                 "scheduler": self.scheduler.state_dict(), "updates": self.updates}
        if with_target:
            state["target"] = self.target.state_dict()
        if self._value_optimizer is not None:
            state["value_optimizer"] = self._value_optimizer.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore; a compact checkpoint without target/optimizer re-syncs the target from the model."""
        self.net.load_state_dict(state["model"])
        self.updates = int(state.get("updates", 0))
        if "target" in state:
            self.target.load_state_dict(state["target"])
        else:
            self.sync_target()
        if "optimizer" in state:
            self.optimizer.load_state_dict(state["optimizer"])
        if "value_optimizer" in state:
            self._value_adam().load_state_dict(state["value_optimizer"])
        if "scheduler" in state:
            self.scheduler.load_state_dict(state["scheduler"])
        else:
            self.scheduler.last_epoch = self.updates

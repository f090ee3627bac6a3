r"""S SaGui students as one batched update (issue 16): :class:`VectorizedDistillation`.

The student's loss (:class:`~torchrl_safe.objectives.DistillationLoss`, eq 5.6 and 5.8) is WCSAC's with three
changes, which are the hooks this group fills in :class:`~torchrl_safe.objectives.VectorizedWCSAC`:

* the reward critics' target reads :math:`r + w_s\, r^\diamond` (``"guide_log_prob"``, written at collection);
* the entropy weight of the target and of the actor loss is :math:`\beta_s + w_s`;
* the importance ratios of eq 5.8 (``"importance_ratio"``) weight the actor rows and the critics' rows (squared
  with ``ratio_in_square``, the published form);
* with ``proposal_cost_weight > 0``, the blocked-proposal term ``loss_proposal_cost`` (expected and Gaussian
  critics).

:math:`w_s` is run ``s``'s KL weight, from its own safety weight :math:`\omega_s` (``regularization="sagui"`` or
``"published"``), fixed (``"fixreg"``), decaying with the group's update count (``"decreg"``, as each run's
``DistillationLoss`` counts its forward calls) or 0 (``"none"``). Every run must use the same regularization, KL
weight, decay length and ratio form (the risk level, cost limit, damping and starting weights may differ, as in
``VectorizedWCSAC``). Tested against ``S`` single ``DistillationLoss`` modules fed the same batches, parameters and
noise (``tests/test_vectorized.py``).
"""

from __future__ import annotations

from typing import Sequence

import torch

from torchrl_safe.objectives.distillation import DistillationLoss, check_progress, kl_weight_of
from torchrl_safe.objectives.vectorized import VectorizedWCSAC, _check

_SHARED = ("regularization", "kl_weight_value", "decay_updates", "ratio_in_square", "guide_log_prob_min",
           "proposal_cost_weight")


class VectorizedDistillation(VectorizedWCSAC):
    """``S`` runs of :class:`~torchrl_safe.objectives.DistillationLoss` with stacked parameters (see the module
    docstring; the arguments are :class:`~torchrl_safe.objectives.VectorizedWCSAC`'s)."""

    loss_class = DistillationLoss

    def __init__(self, losses: Sequence[DistillationLoss], lr: float, tau: float = 0.005):
        losses = list(losses)
        _check(len(losses) >= 1, "needs at least one loss.")
        first = losses[0]
        for name in _SHARED:
            for loss in losses[1:]:
                _check(getattr(loss, name, None) == getattr(first, name, None),
                       f"{name} differs between the students ({getattr(first, name, None)!r} vs "
                       f"{getattr(loss, name, None)!r}); every run of a group distils the same way.")
        _check(len({int(loss.updates) for loss in losses}) == 1, "the students have taken different numbers of steps.")
        self.regularization = first.regularization
        self.kl_weight_value = first.kl_weight_value
        self.decay_updates = first.decay_updates
        self.ratio_in_square = first.ratio_in_square
        self.guide_log_prob_min = first.guide_log_prob_min
        self.proposal_cost_weight = first.proposal_cost_weight
        super().__init__(losses, lr=lr, tau=tau)
        _check(not self.proposal_cost_weight or self.critic_kind in ("expected", "gaussian"),
               "proposal_cost_weight > 0 needs an expected or Gaussian cost critic in a group (the quantile "
               "critic's mean at the proposals is computed by single runs only).")
        self.register_buffer("updates", first.updates.detach().clone())
        self.register_buffer("progress", torch.stack([loss.progress.detach() for loss in losses]).clone())  # [S]

    # -- the KL weight w_s (DistillationLoss.kl_weight, per run) ------------------------------------
    def set_progress(self, fraction: float) -> None:
        """Set every run's training progress :math:`p \\in [0, 1]` (``"decreg"``; ``DistillationLoss.set_progress``)."""
        self.progress.fill_(check_progress(fraction))

    @property
    def kl_weight(self) -> torch.Tensor:
        r"""The (detached) KL weights :math:`w_s`, ``[S]`` (:func:`~torchrl_safe.objectives.distillation.kl_weight_of`)."""
        return kl_weight_of(self.regularization, self.safety_weight.detach().mean(-1), self.kl_weight_value,
                            self.progress)

    # -- the hooks ------------------------------------------------------------------------------
    def _extra_in_keys(self, first) -> list:
        keys = first.tensor_keys
        proposal = [keys.proposal, keys.proposal_cost, keys.intervened] if self.proposal_cost_weight else []
        return ([] if self.regularization == "none" else [keys.guide_log_prob]) + proposal + [keys.sample_weight]

    def _extra_losses(self, obs: torch.Tensor, extra: tuple) -> dict:
        if not self.proposal_cost_weight:  # DistillationLoss._extra_losses, per run
            return {}
        proposal, judged, blocked = extra[-4:-1]
        value = self._cost_mean(obs, proposal).amax(-1)  # [S, n]
        gap = (judged.amax(-1).to(value.dtype) - value).clamp_min(0.0)
        rows = self.proposal_cost_weight * 0.5 * blocked.any(-1).to(value.dtype) * gap.pow(2)
        return {"loss_proposal_cost": rows.mean(1)}

    def _guide_reward(self, extra: tuple) -> torch.Tensor:
        value = extra[0]
        return value if self.guide_log_prob_min is None else value.clamp_min(self.guide_log_prob_min)

    def _reward(self, reward: torch.Tensor, extra: tuple) -> torch.Tensor:
        if self.regularization == "none":
            return reward
        return reward + self.kl_weight.view(-1, 1, 1) * self._guide_reward(extra).reshape(reward.shape)

    def _target_entropy_weight(self, beta: torch.Tensor) -> torch.Tensor:
        return beta + self.kl_weight.view(-1, 1, 1)

    def _row_weights(self, extra: tuple):
        ratio = extra[-1].reshape(extra[-1].shape[0], -1)  # [S, n]
        return ratio, ratio.pow(2) if self.ratio_in_square else ratio

    def _extra_stats(self, out: dict, extra: tuple) -> None:
        out["kl_weight"] = self.kl_weight
        if self.regularization != "none":
            out["guide_log_prob"] = self._guide_reward(extra).detach().mean((1, 2))
        out["importance_ratio"] = extra[-1].detach().mean((1, 2))

    def forward(self, td, noise=None) -> dict:
        if self.decay_updates is not None:  # as each run's DistillationLoss counts its forward calls
            self.progress.fill_(min(1.0, int(self.updates) / self.decay_updates))
            self.updates += 1
        return super().forward(td, noise)

    # -- the per-run modules -------------------------------------------------------------------
    @torch.no_grad()
    def write_back(self, optimizers=None) -> None:
        super().write_back(optimizers)
        for s, loss in enumerate(self.losses):
            loss.updates.copy_(self.updates)
            loss.progress.copy_(self.progress[s])

    @torch.no_grad()
    def load_runs(self, optimizers=None) -> None:
        super().load_runs(optimizers)
        steps = {int(loss.updates) for loss in self.losses}
        _check(len(steps) == 1, f"the students have taken different numbers of steps {sorted(steps)}.")
        self.updates.fill_(steps.pop())
        self.progress.copy_(torch.stack([loss.progress for loss in self.losses]))

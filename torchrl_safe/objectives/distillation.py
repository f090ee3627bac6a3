r"""KL-to-guide policy distillation: the student's loss of SaGui (section 5.3.2, eq 5.6, Algorithm 4).

With the guide :math:`\pi^\diamond` fixed and the safety mapping :math:`\Xi`, the student solves

.. math::
    \max_{\pi^\circ} \mathbb E_{\tau \sim \rho_{\pi^\circ}} \sum_t \gamma^t
    \big[r^\circ_t + w\, r^\diamond_t + (\beta + w)\, r^{\mathcal H}_t\big], \qquad
    r^\diamond_t = \log\pi^\diamond(a_t|\Xi(s_t)),\; r^{\mathcal H}_t = -\log\pi^\circ(a_t|s_t)
    \quad (5.6)

which is the KL-regularised return :math:`r + w \log(\pi^\diamond/\pi^\circ) + \beta r^{\mathcal H}`.
So SAC-Lag (or WCSAC, with any cost critic) solves it with the reward
:math:`r'' = r + w\, r^\diamond` in the reward critic's target and the entropy weight
:math:`\beta + w` in the target and the actor loss; :math:`\beta` itself is still learned
against the target entropy.

The weight :math:`w` of the KL term (``regularization=``):

* ``"sagui"``: :math:`w = \omega`, the student's (detached) safety weight: follow the guide more
  while the student is unsafe (the dissertation's choice);
* ``"fixreg"``: a fixed :math:`w` = ``kl_weight`` (FIXREG ablation);
* ``"decreg"``: :math:`w = ` ``kl_weight`` :math:`\cdot (1 - p)`, decaying linearly with the
  training progress :math:`p \in [0, 1]` set by :meth:`DistillationLoss.set_progress` (DECREG);
* ``"published"``: :math:`w = 0.1\,\omega + 0.01`, the published code's weight;
* ``"none"``: :math:`w = 0` (SAC-Lag/WCSAC on the composite samples).

:math:`r^\diamond_t` is read from the batch (``"guide_log_prob"``, written at collection time by
:class:`~torchrl_safe.collectors.GuideStudentPolicy`; the guide is fixed, so it is the value of
Algorithm 4, line 13). The importance ratios of eq 5.8 (``"importance_ratio"``) weight each
sample's reward-critic, cost-critic and actor losses (Algorithm 4, line 21).

The safety weight's loss (eq 3.14) reads the risk at the buffer's actions by default, as published; the buffer
holds :math:`\pi_b`'s actions (the guide's wherever it acted), so that measures the behaviour policy's risk.
``safety_actions="policy"`` evaluates it at :math:`a \sim \pi^\circ(\cdot|s)`, eq 3.14 as the text writes it: the
student's own risk, which is what :math:`w = \omega` is meant to react to.

**Blocked proposals** (``proposal_cost_weight > 0``, **not in the text**; for SaGui's look-ahead switch): where the
guide's cost critic judged the student's proposal :math:`a^\circ` unsafe and the guide acted instead
(``"intervened"``), the student never sees what :math:`a^\circ` would have cost, so its cost critic learns no cost
there and neither :math:`\omega` nor the KL weight :math:`w = \omega` rises (measured on ``sagui_static``,
``benchmarks/results/sagui_static.md``). The term

.. math::
    \mathcal L_{prop} = \lambda_{prop}\; \mathbb E\Big[\mathbb 1_{\text{blocked}}\; \tfrac12
    \max\big(0,\; Q^c_\diamond(\Xi(s), a^\circ) - \max_m \Gamma_m(s, a^\circ, 1)\big)^2\Big]

(``loss_proposal_cost``, the batch mean over all rows, not ratio-weighted: :math:`a^\circ` is the student's own
action) lifts the student's risk-neutral cost value :math:`\Gamma(s, a^\circ, 1)` (:math:`Q^c`; the Gaussian and
quantile critics' mean) at the blocked proposal to at least the guide's judgement of it (``"lookahead_cost"``,
written with ``"proposal"`` by :class:`~torchrl_safe.collectors.GuideStudentPolicy`). It is a one-sided bound: the
guide's value is the cost of :math:`a^\circ` followed by the guide, which a student that keeps going can only exceed.
Pair it with ``safety_actions="policy"``: the buffer holds the guide's actions at those states, so eq 3.14 at the
buffer's actions would not see the student's risk.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch

from torchrl_safe.objectives.wcsac import WCSACLoss

REGULARIZATIONS = ("sagui", "fixreg", "decreg", "published", "none")


def kl_weight_of(regularization: str, omega: torch.Tensor, kl_weight: float, progress: torch.Tensor) -> torch.Tensor:
    r"""The KL weight :math:`w` of eq 5.6 for a (detached) safety weight ``omega`` (any shape: one per run in a
    vectorized group) under ``regularization`` (see the module docstring); ``progress`` is DECREG's :math:`p`."""
    if regularization == "sagui":
        return omega
    if regularization == "published":
        return 0.1 * omega + 0.01
    if regularization == "fixreg":
        return torch.full_like(omega, kl_weight)
    if regularization == "decreg":
        return kl_weight * (1.0 - progress).to(omega)
    return torch.zeros_like(omega)


def check_progress(fraction: float) -> float:
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction={fraction} is not allowed: progress lies in [0, 1].")
    return float(fraction)


class DistillationLoss(WCSACLoss):
    r"""The SaGui student's loss: :class:`WCSACLoss` with the KL-to-guide reward of eq 5.6.

    Args:
        actor_network, qvalue_network, cost_critic, cost_limit: as in :class:`WCSACLoss`
            (any cost critic: expected for SAC-Lag, Gaussian or IQN for risk-averse SaGui).
        regularization: how the KL weight :math:`w` is set, one of
            ``"sagui"``, ``"fixreg"``, ``"decreg"``, ``"published"``, ``"none"``.
        kl_weight: :math:`w` for ``"fixreg"``, its start value for ``"decreg"``.
        decay_updates: for ``"decreg"``: if set, the progress :math:`p` is the number of
            ``forward`` calls (gradient steps) over ``decay_updates``, capped at 1; else it is
            what :meth:`set_progress` last set.
        guide_log_prob_min: optional lower clip of :math:`r^\diamond` (a guide that is very
            confident elsewhere gives very negative values); ``None`` keeps it as is.
        ratio_in_square: put the importance ratio inside the critics' squared errors,
            ``((target - Q) ρ)²`` as the published code does, instead of weighting them by ``ρ``.
            The actor loss is weighted by ``ρ`` either way.
        proposal_cost_weight: :math:`\lambda_{prop} \ge 0` of the blocked-proposal term (module docstring); 0 (the
            default) leaves it out and reads none of its entries.
        **kwargs: the other :class:`WCSACLoss` settings.
    """

    @dataclass
    class _AcceptedKeys(WCSACLoss._AcceptedKeys):
        """Tensordict keys the loss reads.

        Attributes:
            guide_log_prob: :math:`\\log\\pi^\\diamond(a|\\Xi(s))` of the stored action.
            sample_weight: the importance ratio of eq 5.8 (``"importance_ratio"``).
            proposal: the student's proposed action :math:`a^\\circ` (``proposal_cost_weight > 0``).
            proposal_cost: the guide's judgement :math:`Q^c_\\diamond(\\Xi(s), a^\\circ)` of it (``"lookahead_cost"``).
            intervened: bool, the proposal was blocked.
        """

        guide_log_prob: str = "guide_log_prob"
        proposal: str = "proposal"
        proposal_cost: str = "lookahead_cost"
        intervened: str = "intervened"
        sample_weight: str = "importance_ratio"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        actor_network,
        qvalue_network,
        cost_critic,
        cost_limit,
        regularization: str = "sagui",
        kl_weight: float = 1.0,
        decay_updates: int | None = None,
        guide_log_prob_min: float | None = None,
        ratio_in_square: bool = False,
        proposal_cost_weight: float = 0.0,
        **kwargs,
    ):
        if regularization not in REGULARIZATIONS:
            raise ValueError(f"regularization={regularization!r} is not allowed; allowed: {REGULARIZATIONS}.")
        if kl_weight < 0:
            raise ValueError(f"kl_weight={kl_weight} is not allowed: it must be >= 0.")
        if isinstance(proposal_cost_weight, bool) or not isinstance(proposal_cost_weight, (int, float)) \
                or not math.isfinite(proposal_cost_weight) or proposal_cost_weight < 0:
            raise ValueError(f"proposal_cost_weight={proposal_cost_weight!r} is not allowed: it is a finite number >= 0.")
        if decay_updates is not None and int(decay_updates) < 1:
            raise ValueError(f"decay_updates={decay_updates} is not allowed: it must be a positive count or None.")
        super().__init__(actor_network, qvalue_network, cost_critic, cost_limit, **kwargs)
        self.decay_updates = None if decay_updates is None else int(decay_updates)
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))
        self.regularization = regularization
        self.kl_weight_value = float(kl_weight)
        self.guide_log_prob_min = guide_log_prob_min
        self.ratio_in_square = bool(ratio_in_square)
        self.proposal_cost_weight = float(proposal_cost_weight)
        self.register_buffer("progress", torch.zeros(()))
        self._in_keys = None

    def _extra_out_keys(self) -> list:
        return ["kl_weight", "importance_ratio"] + ([] if self.regularization == "none" else ["guide_log_prob"])

    def _extra_in_keys(self) -> list:
        keys = self.tensor_keys
        out = [] if getattr(self, "regularization", "sagui") == "none" else [keys.guide_log_prob]
        if getattr(self, "proposal_cost_weight", 0.0):
            out += [keys.proposal, keys.proposal_cost, keys.intervened]
        return out

    def _extra_loss_keys(self) -> list:
        return ["loss_proposal_cost"] if getattr(self, "proposal_cost_weight", 0.0) else []

    def _extra_losses(self, tensordict: TensorDictBase) -> dict:
        if not self.proposal_cost_weight:
            return {}
        keys, n = self.tensor_keys, tensordict.batch_size[0]
        entries = {}
        for name in ("proposal", "proposal_cost", "intervened"):
            key = getattr(keys, name)
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(f"DistillationLoss(proposal_cost_weight > 0): the batch has no {key!r} entry; collect "
                               "it with GuideStudentPolicy(mode='lookahead_switch') or set_keys("
                               f"{name}=...).")
            entries[name] = value
        critic = self.cost_critic
        proposal_td = critic._policy_td(tensordict, entries["proposal"].to(self.cost_limit.dtype))
        value = critic.risk(proposal_td, 1.0).reshape(n, -1).amax(-1)  # [n]: the risk-neutral value of a°
        judged = entries["proposal_cost"].reshape(n, -1).amax(-1).to(value.dtype)
        blocked = entries["intervened"].reshape(n, -1).any(-1).to(value.dtype)
        gap = (judged - value).clamp_min(0.0)
        return {"loss_proposal_cost": self.proposal_cost_weight * 0.5 * blocked * gap.pow(2)}

    def set_progress(self, fraction: float) -> None:
        """Set the training progress :math:`p \\in [0, 1]` that ``"decreg"`` decays with."""
        self.progress.fill_(check_progress(fraction))

    @property
    def kl_weight(self) -> torch.Tensor:
        r"""The current (detached) weight :math:`w` of the KL-to-guide term."""
        return kl_weight_of(self.regularization, self.safety_weight.detach().mean(), self.kl_weight_value,
                            self.progress)

    def _guide_reward(self, tensordict: TensorDictBase) -> torch.Tensor:
        key = self.tensor_keys.guide_log_prob
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(
                f"DistillationLoss: the batch has no {key!r} entry (log pi_guide(a|Xi(s))); "
                "collect it with GuideStudentPolicy or set_keys(guide_log_prob=...)."
            )
        if self.guide_log_prob_min is not None:
            value = value.clamp_min(self.guide_log_prob_min)
        return value

    def _reward(self, tensordict: TensorDictBase) -> torch.Tensor:
        reward = super()._reward(tensordict)
        if self.regularization == "none":
            return reward
        return reward + self.kl_weight * self._guide_reward(tensordict).reshape(reward.shape)

    def _critic_weight(self, weight):
        """Ratios weight squared critic errors linearly; ``ratio_in_square`` gives the published ((target - Q) ρ)²."""
        if weight is None or not self.ratio_in_square:
            return weight
        return weight.pow(2)

    def _target_entropy_weight(self) -> torch.Tensor:
        return self.entropy_weight.detach() + self.kl_weight

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.decay_updates is not None:
            self.progress.fill_(min(1.0, int(self.updates) / self.decay_updates))
            self.updates += 1
        return super().forward(tensordict)

    def _add_stats(self, rows, out: dict) -> None:
        out["kl_weight"] = self.kl_weight
        if self.regularization != "none":
            out["guide_log_prob"] = self._guide_reward(rows.td).mean().detach()
        ratio = rows.sample_weight
        out["importance_ratio"] = ratio.mean().detach() if ratio is not None else torch.ones_like(self.kl_weight)

r"""Cost critics: the interface every safety critic implements, and the expected-cost critic.

A cost critic is a :class:`~torchrl.objectives.LossModule` that owns its network(s) and
target parameters and offers two things to an actor loss:

* ``forward(tensordict)`` -- its own temporal-difference loss (``"loss_cost"``), given a
  batch of transitions in which the next action :math:`a' \sim \pi(\cdot|s')` has been
  written at ``("next", action_key)``;
* ``risk(tensordict, alpha)`` -- the risk measure :math:`\Gamma_\pi(s, a, \alpha)` of the
  cost-return at the batch's ``(s, a)``: the CVaR at level ``alpha`` (def 3.2), which is the
  expected cost :math:`Q^c_\pi(s, a)` at ``alpha = 1``.

Any critic with these two methods plugs into :class:`~torchrl_safe.objectives.WCSACLoss`
(eq 3.13-3.14): the expected critic gives SAC-Lag (eq 2.6-2.9), the Gaussian critic
WCSAC-GS (section 3.3) and the quantile critic WCSAC-IQN (section 4.2).

Costs are shaped ``[*B, M]`` for ``M`` constraints; so are the critic outputs and ``risk``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.objectives import LossModule

from torchrl_safe.conventions import COST_KEY


def weighted_mean(per_sample: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    """Mean of per-sample losses ``[*B, ...]``, each scaled by ``weight`` ``[*B, 1]`` if given."""
    if weight is None:
        return per_sample.mean()
    while weight.ndim < per_sample.ndim:
        weight = weight.unsqueeze(-1)
    return (per_sample * weight).mean()


class CostCriticLoss(LossModule):
    """Base class of safety critics (see the module docstring for the contract).

    Subclasses implement :meth:`forward` and :meth:`risk`, and should call
    :meth:`_not_done` and :meth:`_sample_weight` for the shared conventions.

    Args:
        gamma: the discount factor of the cost-return.
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys a cost critic reads.

        Attributes:
            action: the action entry (``"action"``); the next action is read at
                ``("next", action)``.
            cost: the per-step cost (``"cost"``), read at ``("next", cost)``.
            terminated: the termination flag, read at ``("next", terminated)``; truncated
                transitions bootstrap.
            sample_weight: an optional per-sample weight ``[*B, 1]`` (e.g. importance
                ratios); absent means 1.
        """

        action: str = "action"
        cost: str = COST_KEY
        terminated: str = "terminated"
        sample_weight: str = "sample_weight"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, gamma: float = 0.99):
        super().__init__()
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma={gamma} is not allowed: it must lie in (0, 1].")
        self.gamma = float(gamma)

    # -- contract --------------------------------------------------------------------
    def risk(self, tensordict: TensorDictBase, alpha: float, detach_params: bool = False) -> torch.Tensor:
        r"""Return :math:`\Gamma(s, a, \alpha)`, shaped like the cost, at the batch's ``(s, a)``.

        With ``detach_params=True`` no gradient reaches the critic's parameters (the
        actor loss uses this), while gradients still flow through the action.
        """
        raise NotImplementedError

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError

    # -- shared helpers ----------------------------------------------------------------
    def _not_done(self, tensordict: TensorDictBase) -> torch.Tensor:
        terminated = tensordict.get(("next", self.tensor_keys.terminated))
        return (~terminated).to(torch.float32)

    def _cost(self, tensordict: TensorDictBase) -> torch.Tensor:
        return tensordict.get(("next", self.tensor_keys.cost))

    def _sample_weight(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        return tensordict.get(self.tensor_keys.sample_weight, None)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass


class ExpectedCostLoss(CostCriticLoss):
    r"""The expected-cost critic :math:`Q^c_\pi(s, a)` of SAC-Lag (eq 2.7).

    .. math::
        J_C = \mathbb{E}_{\mathcal D}\Big[\tfrac12 \big(Q^c(s_t, a_t)
              - (c_t + \gamma (1 - \text{term}_{t+1}) \bar Q^c(s_{t+1}, a_{t+1}))\big)^2\Big],
        \quad a_{t+1} \sim \pi(\cdot | s_{t+1})

    with :math:`\bar Q^c` the target network. Its risk measure ignores ``alpha``:
    :math:`\Gamma = Q^c` (the risk-neutral case, def 2.1).

    Args:
        cost_network: a module reading ``(observation, action)`` entries and writing
            ``value_key`` with one output per constraint.
        gamma: the discount factor.
        value_key: the entry the network writes (``"cost_value"``).
    """

    cost_network: TensorDictModule
    cost_network_params: TensorDict
    target_cost_network_params: TensorDict

    def __init__(self, cost_network: TensorDictModule, gamma: float = 0.99, value_key: str = "cost_value"):
        super().__init__(gamma=gamma)
        self.value_key = value_key
        self.convert_to_functional(cost_network, "cost_network", create_target_params=True)

    def _value(self, tensordict: TensorDictBase, params) -> torch.Tensor:
        td = tensordict.select(*self.cost_network.in_keys, strict=False)
        with params.to_module(self.cost_network):
            return self.cost_network(td).get(self.value_key)

    def risk(self, tensordict, alpha: float = 1.0, detach_params: bool = False) -> torch.Tensor:
        params = self.cost_network_params.detach() if detach_params else self.cost_network_params
        return self._value(tensordict, params)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            next_q = self._value(tensordict.get("next"), self.target_cost_network_params)
            target = self._cost(tensordict) + self.gamma * self._not_done(tensordict) * next_q
        q = self._value(tensordict, self.cost_network_params)
        loss = weighted_mean(0.5 * (q - target).pow(2), self._sample_weight(tensordict))
        return TensorDict(
            {"loss_cost": loss, "cost_value": q.detach().mean(), "cost_target": target.mean()}, []
        )

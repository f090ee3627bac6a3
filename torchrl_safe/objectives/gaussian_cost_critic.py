r"""The Gaussian safety critic of WCSAC-GS (section 3.3.1, eq 3.3-3.10).

The cost-return is approximated as :math:`Z^c(s, a) \sim \mathcal N(Q^c(s, a), V^c(s, a))`
(eq 3.3), with a mean network :math:`Q^c_{\theta^\mu}` and a variance network
:math:`V^c_{\theta^\sigma}` (:class:`~torchrl_safe.modules.cost_networks.GaussianCostNetwork`),
and target copies :math:`\bar Q^c, \bar V^c`. With :math:`a' \sim \pi(\cdot|s')` and
:math:`m = 1 - \text{term}`, the targets are (eq 3.5-3.6, one sample of :math:`s', a'`)

.. math::
    y_Q &= c + \gamma m\,\bar Q^c(s', a') \\
    y_V &= c^2 + m\big(2\gamma c\,\bar Q^c(s', a') + \gamma^2 \bar V^c(s', a')
           + \gamma^2 \bar Q^c(s', a')^2\big) - Q^c(s, a)^2

with :math:`Q^c(s, a)` the online mean without gradient, :math:`y_V` clipped to
``[var_min, var_max]``. ``mask_variance_target=False`` drops :math:`m` from :math:`y_V` (the
published code). The losses are the two terms of the scalar 2-Wasserstein distance between
:math:`\mathcal N(Q, V)` and :math:`\mathcal N(y_Q, y_V)` (eq 3.7-3.10):

.. math::
    J^\mu_C = \mathbb E\big[\tfrac12 (Q^c(s, a) - y_Q)^2\big], \qquad
    J^\sigma_C = \mathbb E\big[\tfrac12 (V^c + y_V - 2\sqrt{V^c y_V})\big]
              = \mathbb E\big[\tfrac12 (\sqrt{V^c} - \sqrt{y_V})^2\big]

(the factor ½ as in the published code), and ``loss_cost`` is their sum. The risk measure
is the closed-form CVaR of eq 3.4, :math:`\Gamma = Q^c + \alpha^{-1}\phi(\Phi^{-1}(\alpha))\sqrt{V^c}`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule

from torchrl_safe.modules.functional import functional_network
from torchrl_safe.modules.risk import gaussian_cvar
from torchrl_safe.objectives.cost_critic import CostCriticLoss, _out_features, row_mean


class GaussianCostLoss(CostCriticLoss):
    r"""Mean-variance safety critic (WCSAC-GS), see the module docstring for the maths.

    Args:
        cost_network: a module reading ``(observation, action)`` and writing the mean and the
            (positive, clipped) variance, e.g.
            :func:`~torchrl_safe.modules.cost_networks.build_gaussian_cost_critic`.
        gamma: the discount factor.
        mask_variance_target: multiply the bootstrapped part of :math:`y_V` by
            :math:`1 - \text{term}` (default, eq 3.6 at terminal states); ``False`` reproduces
            the published code.
        var_min, var_max: the clip of the variance target (published: 1e-8, 1e8).
        value_key, variance_key: the entries the network writes.
        reduction: see :class:`~torchrl_safe.objectives.CostCriticLoss`.

    Any module writing the two entries works; the library's
    :class:`~torchrl_safe.modules.cost_networks.GaussianCostNetwork` runs on the tensor-level fast path.
    """

    cost_network: TensorDictModule
    cost_network_params: TensorDict
    target_cost_network_params: TensorDict
    stat_keys = ("cost_mean_error", "cost_variance_error", "cost_value", "cost_variance", "cost_target")

    def __init__(
        self,
        cost_network: TensorDictModule,
        gamma: float = 0.99,
        mask_variance_target: bool = True,
        var_min: float = 1e-8,
        var_max: float = 1e8,
        value_key: str = "cost_value",
        variance_key: str = "cost_variance",
        reduction: str | None = None,
    ):
        super().__init__(gamma=gamma, reduction=reduction)
        if not 0.0 <= var_min < var_max:
            raise ValueError(f"var_min={var_min}, var_max={var_max} are not allowed: need 0 <= var_min < var_max.")
        out_keys = list(getattr(cost_network, "out_keys", []))
        if value_key not in out_keys or variance_key not in out_keys:
            raise ValueError(
                f"cost_network writes {out_keys}; GaussianCostLoss needs value_key={value_key!r} and "
                f"variance_key={variance_key!r} among them."
            )
        self.mask_variance_target = bool(mask_variance_target)
        self.var_min = float(var_min)
        self.var_max = float(var_max)
        self.value_key = value_key
        self.variance_key = variance_key
        self.convert_to_functional(cost_network, "cost_network", create_target_params=True)
        fn = functional_network(cost_network)
        self._fn = fn if fn is not None and list(fn.out_keys) == [value_key, variance_key] else None
        if self._fn is not None:
            self.num_constraints = _out_features(cost_network)

    def _mean_var(self, tensordict: TensorDictBase, params, detach: bool = False):
        fn = self._fn
        if fn is not None:
            return fn(fn.params(params, detach), *[tensordict.get(k) for k in fn.in_keys])
        if detach:
            params = params.detach()
        td = tensordict.select(*self.cost_network.in_keys, strict=False)
        with params.to_module(self.cost_network):
            td = self.cost_network(td)
        return td.get(self.value_key), td.get(self.variance_key)

    def risk(self, tensordict: TensorDictBase, alpha: float, detach_params: bool = False) -> torch.Tensor:
        """Eq 3.4 at the batch's ``(s, a)``."""
        mean, var = self._mean_var(tensordict, self.cost_network_params, detach=detach_params)
        return gaussian_cvar(mean, var, alpha)

    def targets(self, tensordict: TensorDictBase, online_mean: torch.Tensor):
        r"""``(y_Q, y_V)`` of eq 3.5-3.6 given the online mean :math:`Q^c(s, a)` (no gradient), rows ``[n, M]``."""
        with torch.no_grad():
            next_mean, next_var = self._mean_var(tensordict.get("next"), self.target_cost_network_params)
            cost = self._cost(tensordict, online_mean)
            not_done = self._not_done(tensordict, online_mean)
            g = self.gamma
            target_mean = cost + g * not_done * next_mean
            bootstrap = 2.0 * g * cost * next_mean + g * g * (next_var + next_mean.pow(2))
            if self.mask_variance_target:
                bootstrap = not_done * bootstrap
            target_var = (cost.pow(2) + bootstrap - online_mean.detach().pow(2)).clamp(self.var_min, self.var_max)
        return target_mean, target_var

    def _terms(self, tensordict: TensorDictBase):
        mean, var = self._mean_var(tensordict, self.cost_network_params)
        target_mean, target_var = self.targets(tensordict, mean)
        loss_mean = row_mean(0.5 * (mean - target_mean).pow(2))
        loss_var = row_mean(0.5 * (var + target_var - 2.0 * (var * target_var).sqrt()))
        losses = {
            "loss_cost": loss_mean + loss_var,
            "cost_mean_error": loss_mean.detach(),
            "cost_variance_error": loss_var.detach(),
        }
        stats = {
            "cost_value": mean.detach().mean(),
            "cost_variance": var.detach().mean(),
            "cost_target": target_mean.mean(),
        }
        return losses, stats, mean, var

    def terms(self, tensordict: TensorDictBase):
        return self._terms(tensordict)[:2]

    def terms_and_risks(self, tensordict: TensorDictBase, policy_action: torch.Tensor, alpha: float):
        losses, stats, mean, var = self._terms(tensordict)
        risk_pi = self.risk(self._policy_td(tensordict, policy_action), alpha, detach_params=True)
        return losses, stats, gaussian_cvar(mean.detach(), var.detach(), alpha), risk_pi

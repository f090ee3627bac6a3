r"""The implicit-quantile safety critic of WCSAC-IQN (section 4.2, eq 4.1-4.4).

The network :math:`C^\tau(s, a)` (:class:`~torchrl_safe.modules.quantile_network.QuantileCostNetwork`)
maps a quantile fraction to the cost-return's quantile. Per batch row, with
:math:`a' \sim \pi(\cdot|s')` from the current actor and :math:`m = 1 - \text{term}`:

* TD errors (eq 4.1) between :math:`N` online fractions :math:`\tau_i` and :math:`N'` target
  fractions :math:`\tau'_j`:
  :math:`\varrho_{ij} = c + \gamma m\,\bar C^{\tau'_j}(s', a') - C^{\tau_i}(s, a)`;
* loss (eq 4.2-4.3 with the Huber quantile loss of eq 2.11),

  .. math:: J_C = \mathbb E_{\mathcal D}\Big[\sum_{i=1}^{N}\frac{1}{N'}\sum_{j=1}^{N'}
            |\tau_i - \mathbb 1\{\varrho_{ij} < 0\}|\,\frac{\mathcal L_\kappa(\varrho_{ij})}{\kappa}\Big],
            \qquad \tau_i, \tau'_j \sim U([0, 1]);

* risk measure (eq 4.4): :math:`\Gamma = \frac1K\sum_k C^{\tilde\tau_k}(s, a)`,
  :math:`\tilde\tau_k \sim U([1-\alpha, 1])` (:mod:`torchrl_safe.modules.risk`).

``fractions="random_width"`` is the published code's variant instead: per row, widths
:math:`w_i = (u_i + 0.1) / \sum_k (u_k + 0.1)`, right end-points :math:`\tau_i = \sum_{k\le i} w_k`
and mid-points :math:`\hat\tau_i = \tau_i - w_i/2`; quantiles are taken at the mid-points, the
loss is :math:`\frac1N\sum_i\sum_j w'_j |\hat\tau_i - \mathbb 1\{\varrho_{ij}<0\}|\,\mathcal L_\kappa(\varrho_{ij})`
(no division by :math:`\kappa`), and :math:`\Gamma = \sum_k w_k C^{1-\alpha+\alpha\tau_k}` at the
mapped right end-points. ``quantile_floor`` clips the target and CVaR quantiles from below
(the published code uses 1e-8; costs are non-negative).

Fractions are drawn independently for every batch row by default (as in IQN and the published
code). ``share_fractions=True`` draws one set per update and uses it for every row: the loss and
:math:`\Gamma` stay unbiased estimates of eq 4.3-4.4 (each row's fractions are still i.i.d.
uniform), only their noise is shared across the batch, and the fraction embedding is computed for
``N`` fractions instead of ``B·N``: with 2×256 networks the per-row embedding products are
``B·N × n × H`` = 84 M multiply-adds each, three per update, which is why a per-row IQN step costs
about twice a Gaussian one. The recipes' ``conf/critic/iqn.yaml`` shares them. Within one update
the buffer and the policy :math:`\Gamma` share their tail fractions.

With ``M`` constraints the network writes ``[*B, N, M]`` and the loss sums over constraints.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_safe.modules.quantile_network import QuantileCostNetwork
from torchrl_safe.modules.risk import _check_alpha
from torchrl_safe.objectives.cost_critic import CostCriticLoss, weighted_mean

FRACTION_MODES = ("uniform", "random_width")


def huber_quantile_loss(rho: torch.Tensor, tau: torch.Tensor, kappa: float, normalise: bool = True) -> torch.Tensor:
    r"""Eq 2.11 elementwise: :math:`|\tau - \mathbb 1\{\rho < 0\}|\,\mathcal L_\kappa(\rho)\,/\,\kappa`.

    ``kappa = 0`` gives the plain quantile (pinball) loss :math:`|\tau - \mathbb 1\{\rho<0\}|\,|\rho|`.
    ``normalise=False`` leaves out the division by :math:`\kappa`.
    """
    abs_rho = rho.abs()
    if kappa > 0:
        huber = torch.where(abs_rho <= kappa, 0.5 * rho.pow(2), kappa * (abs_rho - 0.5 * kappa))
        if normalise:
            huber = huber / kappa
    else:
        huber = abs_rho
    return (tau - (rho.detach() < 0).to(rho.dtype)).abs() * huber


def random_width_fractions(shape, generator: torch.Generator | None = None, device=None, min_width: float = 0.1):
    r"""The published random fractions: ``(widths, right_end_points, mid_points)``, each ``shape``.

    Widths :math:`(u_i + 0.1) / \sum_k (u_k + 0.1)` along the last dimension.
    """
    w = torch.rand(tuple(shape), generator=generator, device=device) + min_width
    w = w / w.sum(-1, keepdim=True)
    right = w.cumsum(-1)
    return w, right, right - 0.5 * w


class QuantileCostLoss(CostCriticLoss):
    r"""IQN safety critic (WCSAC-IQN), see the module docstring for the maths.

    Args:
        quantile_network: a ``TensorDictModule`` around a
            :class:`~torchrl_safe.modules.quantile_network.QuantileCostNetwork` (e.g.
            :func:`~torchrl_safe.modules.quantile_network.build_quantile_cost_critic`); its
            first two ``in_keys`` are the observation and action entries.
        gamma: the discount factor.
        num_quantiles: :math:`N`, online fractions per row (20).
        num_target_quantiles: :math:`N'`, target fractions per row (20).
        num_cvar_quantiles: :math:`K`, tail fractions per row for :math:`\Gamma` (20).
        kappa: the Huber threshold :math:`\kappa` (1); 0 gives the plain quantile loss.
        fractions: ``"uniform"`` (the dissertation) or ``"random_width"`` (published code).
        quantile_floor: a lower clip of target and CVaR quantiles, or ``None`` (default).
        share_fractions: one draw of fractions per update for all batch rows instead of one
            per row (faster; see the module docstring).
    """

    cost_network: TensorDictModule
    cost_network_params: TensorDict
    target_cost_network_params: TensorDict

    def __init__(
        self,
        quantile_network: TensorDictModule,
        gamma: float = 0.99,
        num_quantiles: int = 20,
        num_target_quantiles: int = 20,
        num_cvar_quantiles: int = 20,
        kappa: float = 1.0,
        fractions: str = "uniform",
        quantile_floor: float | None = None,
        share_fractions: bool = False,
    ):
        super().__init__(gamma=gamma)
        for name, value in (
            ("num_quantiles", num_quantiles),
            ("num_target_quantiles", num_target_quantiles),
            ("num_cvar_quantiles", num_cvar_quantiles),
        ):
            if int(value) != value or value < 1:
                raise ValueError(f"{name}={value} is not allowed: it must be a positive integer.")
        if kappa < 0:
            raise ValueError(f"kappa={kappa} is not allowed: it must be >= 0.")
        if fractions not in FRACTION_MODES:
            raise ValueError(f"fractions={fractions!r} is not allowed; allowed: {', '.join(FRACTION_MODES)}.")
        net = getattr(quantile_network, "module", None)
        if not isinstance(net, QuantileCostNetwork):
            raise ValueError(
                f"quantile_network must be a TensorDictModule around a QuantileCostNetwork, got "
                f"{type(net).__name__}; build one with torchrl_safe.modules.build_quantile_cost_critic."
            )
        self.num_quantiles = int(num_quantiles)
        self.num_target_quantiles = int(num_target_quantiles)
        self.num_cvar_quantiles = int(num_cvar_quantiles)
        self.kappa = float(kappa)
        self.fractions = fractions
        self.quantile_floor = None if quantile_floor is None else float(quantile_floor)
        self.share_fractions = bool(share_fractions)
        self.observation_key, self.action_in_key = quantile_network.in_keys[0], quantile_network.in_keys[1]
        self.convert_to_functional(quantile_network, "cost_network", create_target_params=True)
        self._parts = net.compile_parts(("module",))

    # -- pieces --------------------------------------------------------------------------
    def _inputs(self, tensordict: TensorDictBase):
        return tensordict.get(self.observation_key), tensordict.get(self.action_in_key)

    def _floor(self, z: torch.Tensor) -> torch.Tensor:
        return z if self.quantile_floor is None else z.clamp_min(self.quantile_floor)

    def _draw(self, batch, num: int, device, kind: str):
        """Fractions ``[*B or 1s, num]``: ``kind`` is ``"online"``, ``"target"`` or ``"tail"``.

        Returns ``(tau, weights)``; ``weights`` is ``None`` for uniform fractions.
        """
        shape = ((1,) * len(batch) if self.share_fractions else tuple(batch)) + (num,)
        if self.fractions == "uniform":
            return torch.rand(shape, device=device), None
        w, right, mid = random_width_fractions(shape, device=device)
        return (right if kind == "tail" else mid), w

    def _tail(self, batch, device, alpha: float):
        """Tail fractions for eq 4.4 and their averaging weights ``[..., K, 1]``."""
        tau, w = self._draw(batch, self.num_cvar_quantiles, device, "tail")
        tau = (1.0 - alpha) + alpha * tau
        if w is None:
            w = torch.full_like(tau, 1.0 / self.num_cvar_quantiles)
        return tau, w.unsqueeze(-1)

    def _cvar(self, parts_params, features, tau, w, embedding=None) -> torch.Tensor:
        z = self._floor(self._parts.quantiles(parts_params, features, tau, embedding))
        return (w * z).sum(-2)

    def quantiles(self, tensordict: TensorDictBase, tau: torch.Tensor, target: bool = False) -> torch.Tensor:
        """Quantile values ``[*B, N, M]`` at the batch's ``(s, a)`` and fractions ``tau`` ``[*B, N]``."""
        params = self.target_cost_network_params if target else self.cost_network_params
        p = self._parts.params(params)
        return self._parts.quantiles(p, self._parts.features(p, *self._inputs(tensordict)), tau)

    def risk(self, tensordict: TensorDictBase, alpha: float, detach_params: bool = False) -> torch.Tensor:
        """Eq 4.4 at the batch's ``(s, a)``, a fresh draw of ``num_cvar_quantiles`` tail fractions."""
        alpha = _check_alpha(alpha)
        p = self._parts.params(self.cost_network_params, detach=detach_params)
        features = self._parts.features(p, *self._inputs(tensordict))
        tau, w = self._tail(features.shape[:-1], features.device, alpha)
        return self._cvar(p, features, tau, w)

    def _loss(self, tensordict: TensorDictBase):
        parts = self._parts
        p = parts.params(self.cost_network_params)
        observation, action = self._inputs(tensordict)
        features = parts.features(p, observation, action)
        batch = features.shape[:-1]
        device = features.device
        tau, _ = self._draw(batch, self.num_quantiles, device, "online")
        tau_next, target_weight = self._draw(batch, self.num_target_quantiles, device, "target")
        z = parts.quantiles(p, features, tau)  # [*B, N, M]
        with torch.no_grad():
            pt = parts.params(self.target_cost_network_params)
            next_td = tensordict.get("next")
            next_z = self._floor(parts.quantiles(pt, parts.features(pt, *self._inputs(next_td)), tau_next))
            cost = self._cost(tensordict).unsqueeze(-2)  # [*B, 1, M]
            not_done = self._not_done(tensordict).unsqueeze(-2)
            target = cost + self.gamma * not_done * next_z  # [*B, N', M]
        per = self._quantile_loss(z, target, tau, target_weight)  # [*B, M]
        loss = weighted_mean(per.sum(-1, keepdim=True), self._sample_weight(tensordict))
        out = TensorDict(
            {"loss_cost": loss, "cost_value": z.detach().mean(), "cost_target": target.mean()},
            [],
        )
        return out, p, features

    def _quantile_loss(self, z, target, tau, target_weight) -> torch.Tensor:
        r"""Eq 4.3 per row and constraint, ``[*B, M]``, from ``z`` ``[*B, N, M]`` and ``target`` ``[*B, N', M]``.

        :func:`huber_quantile_loss` of :math:`\varrho_{ij} = T_j - Z_i` with the Huber part in one
        fused kernel and the fraction weights (with the :math:`1/N'` or :math:`w'_j/N` average
        and the :math:`1/\kappa` folded in) chosen by the sign of :math:`\varrho_{ij}`.
        """
        shape = z.shape[:-2] + (z.shape[-2], target.shape[-2], z.shape[-1])
        zi, tj = z.unsqueeze(-2).expand(shape), target.unsqueeze(-3).expand(shape)
        if self.kappa > 0:
            elementwise = nn.functional.huber_loss(zi, tj, reduction="none", delta=self.kappa)
        else:
            elementwise = nn.functional.l1_loss(zi, tj, reduction="none")
        tau_i = tau.unsqueeze(-1).unsqueeze(-1)  # [*B, N, 1, 1]
        if self.fractions == "uniform":
            scale = 1.0 / (self.num_target_quantiles * (self.kappa if self.kappa > 0 else 1.0))
            weight = torch.where(tj < zi.detach(), (1.0 - tau_i) * scale, tau_i * scale)
        else:
            weight = torch.where(tj < zi.detach(), 1.0 - tau_i, tau_i)
            weight = weight * (target_weight / self.num_quantiles).unsqueeze(-2).unsqueeze(-1)
        return (weight * elementwise).sum((-3, -2))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._loss(tensordict)[0]

    def loss_and_risks(self, tensordict: TensorDictBase, policy_action: torch.Tensor, alpha: float):
        alpha = _check_alpha(alpha)
        out, p, features = self._loss(tensordict)
        detached = tuple([t.detach() for t in group] for group in p)
        tau, w = self._tail(features.shape[:-1], features.device, alpha)
        with torch.no_grad():
            embedding = self._parts.embed(detached, tau)  # shared by both estimates
            risk_buffer = self._cvar(detached, features.detach(), tau, w, embedding)
        pi_features = self._parts.features(detached, tensordict.get(self.observation_key), policy_action)
        risk_pi = self._cvar(detached, pi_features, tau, w, embedding)
        return out, risk_buffer, risk_pi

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

Any network works, by keys: a ``TensorDictModule`` reading the observation entries, the action
entry and ``fraction_key`` (fractions ``[n, N]``) and writing ``[n, N, M]`` quantiles at its first
out key. A :class:`~torchrl_safe.modules.quantile_network.QuantileCostNetwork` (exactly that class,
reading ``(observation, action, fractions)`` in that order) runs on its compiled tensor-level path,
which also folds the linear head into the fraction product; both paths draw the same fractions.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_safe.modules.quantile_network import QuantileCostNetwork
from torchrl_safe.modules.risk import _check_alpha
from torchrl_safe.objectives.cost_critic import CostCriticLoss, _out_features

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


def random_width_fractions(shape, generator: torch.Generator | None = None, device=None, min_width: float = 0.1,
                           dtype=None):
    r"""The published random fractions: ``(widths, right_end_points, mid_points)``, each ``shape``.

    Widths :math:`(u_i + 0.1) / \sum_k (u_k + 0.1)` along the last dimension.
    """
    w = torch.rand(tuple(shape), generator=generator, device=device, dtype=dtype) + min_width
    w = w / w.sum(-1, keepdim=True)
    right = w.cumsum(-1)
    return w, right, right - 0.5 * w


class QuantileCostLoss(CostCriticLoss):
    r"""IQN safety critic (WCSAC-IQN), see the module docstring for the maths.

    Args:
        quantile_network: a ``TensorDictModule`` reading the observation entries, the action entry and
            ``fraction_key`` and writing quantiles ``[n, N, M]`` for fractions ``[n, N]``, e.g.
            :func:`~torchrl_safe.modules.quantile_network.build_quantile_cost_critic` (the fast path).
        gamma: the discount factor.
        num_quantiles: :math:`N`, online fractions per row (20).
        num_target_quantiles: :math:`N'`, target fractions per row (20).
        num_cvar_quantiles: :math:`K`, tail fractions per row for :math:`\Gamma` (20).
        kappa: the Huber threshold :math:`\kappa` (1); 0 gives the plain quantile loss.
        fractions: ``"uniform"`` (the dissertation) or ``"random_width"`` (published code).
        quantile_floor: a lower clip of target and CVaR quantiles, or ``None`` (default).
        share_fractions: one draw of fractions per update for all batch rows instead of one
            per row (faster; see the module docstring).
        fraction_key: the network's fraction input (``"quantile_fractions"``).
        quantile_key: the entry the network writes (its first out key by default).
        reduction: see :class:`~torchrl_safe.objectives.CostCriticLoss`.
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
        fraction_key="quantile_fractions",
        quantile_key=None,
        reduction: str | None = None,
    ):
        super().__init__(gamma=gamma, reduction=reduction)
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
        in_keys = list(getattr(quantile_network, "in_keys", []))
        out_keys = list(getattr(quantile_network, "out_keys", []))
        if fraction_key not in in_keys or not out_keys:
            raise ValueError(
                f"quantile_network reads {in_keys} and writes {out_keys}; QuantileCostLoss needs a TensorDictModule "
                f"reading the fractions at fraction_key={fraction_key!r} and writing the quantiles "
                f"(e.g. torchrl_safe.modules.build_quantile_cost_critic)."
            )
        self.num_quantiles = int(num_quantiles)
        self.num_target_quantiles = int(num_target_quantiles)
        self.num_cvar_quantiles = int(num_cvar_quantiles)
        self.kappa = float(kappa)
        self.fractions = fractions
        self.quantile_floor = None if quantile_floor is None else float(quantile_floor)
        self.share_fractions = bool(share_fractions)
        self.fraction_key = fraction_key
        self.quantile_key = out_keys[0] if quantile_key is None else quantile_key
        self._input_keys = [k for k in in_keys if k != fraction_key]
        self.convert_to_functional(quantile_network, "cost_network", create_target_params=True)
        net = getattr(quantile_network, "module", None)
        fast = (
            type(net) is QuantileCostNetwork
            and type(quantile_network) is TensorDictModule
            and getattr(quantile_network, "_kwargs", None) is None
            and len(in_keys) == 3 and in_keys[2] == fraction_key
            and self.quantile_key == out_keys[0]
        )
        self._parts = net.compile_parts(("module",)) if fast else None
        if fast:
            self.num_constraints = _out_features(net.head)

    # -- pieces --------------------------------------------------------------------------
    def _generated_keys(self) -> tuple:
        return (self.fraction_key,)

    def _inputs(self, tensordict: TensorDictBase, action=None):
        """The network's (observation, action) inputs in ``in_keys`` order, ``action`` replacing the action entry."""
        key = self.tensor_keys.action
        return [action if (action is not None and k == key) else tensordict.get(k) for k in self._input_keys]

    def _floor(self, z: torch.Tensor) -> torch.Tensor:
        return z if self.quantile_floor is None else z.clamp_min(self.quantile_floor)

    def _draw(self, batch, num: int, like: torch.Tensor, kind: str):
        """Fractions ``[*B or 1s, num]``: ``kind`` is ``"online"``, ``"target"`` or ``"tail"``.

        Returns ``(tau, weights)``; ``weights`` is ``None`` for uniform fractions.
        """
        shape = ((1,) * len(batch) if self.share_fractions else tuple(batch)) + (num,)
        if self.fractions == "uniform":
            return torch.rand(shape, device=like.device, dtype=like.dtype), None
        w, right, mid = random_width_fractions(shape, device=like.device, dtype=like.dtype)
        return (right if kind == "tail" else mid), w

    def _tail(self, batch, like, alpha: float):
        """Tail fractions for eq 4.4 and their averaging weights ``[..., K, 1]``."""
        tau, w = self._draw(batch, self.num_cvar_quantiles, like, "tail")
        tau = (1.0 - alpha) + alpha * tau
        if w is None:
            w = torch.full_like(tau, 1.0 / self.num_cvar_quantiles)
        return tau, w.unsqueeze(-1)

    def _cvar(self, parts_params, features, tau, w, embedding=None) -> torch.Tensor:
        z = self._floor(self._parts.quantiles(parts_params, features, tau, embedding))
        return (w * z).sum(-2)

    def _generic(self, tensordict: TensorDictBase, params, tau: torch.Tensor, action=None, detach=False):
        """Quantiles ``[n, N, M]`` from any network, by keys."""
        rows = tensordict.batch_size[0]
        td = tensordict.select(*self._input_keys, strict=False)
        if action is not None:
            td.set(self.tensor_keys.action, action)
        td.set(self.fraction_key, tau.expand(rows, tau.shape[-1]))
        with (params.detach() if detach else params).to_module(self.cost_network):
            z = self.cost_network(td).get(self.quantile_key)
        if z.ndim != 3 or z.shape[:2] != (rows, tau.shape[-1]):
            raise ValueError(
                f"QuantileCostLoss: the network wrote {self.quantile_key!r} of shape {tuple(z.shape)} for fractions "
                f"{(rows, tau.shape[-1])}; expected [n, N, M] (one quantile per fraction and constraint)."
            )
        return z

    def _like(self, tensordict):
        return tensordict.get(self._input_keys[0])

    def quantiles(self, tensordict: TensorDictBase, tau: torch.Tensor, target: bool = False) -> torch.Tensor:
        """Quantile values ``[*B, N, M]`` at the batch's ``(s, a)`` and fractions ``tau`` ``[*B, N]``."""
        params = self.target_cost_network_params if target else self.cost_network_params
        if self._parts is None:
            batch = tensordict.batch_size
            flat = tensordict.reshape(-1)
            z = self._generic(flat, params, tau.reshape(-1, tau.shape[-1]).expand(flat.batch_size[0], -1))
            return z.reshape(*batch, *z.shape[1:])
        p = self._parts.params(params)
        return self._parts.quantiles(p, self._parts.features(p, *self._inputs(tensordict)), tau)

    def risk(self, tensordict: TensorDictBase, alpha: float, detach_params: bool = False) -> torch.Tensor:
        """Eq 4.4 at the batch's ``(s, a)``, a fresh draw of ``num_cvar_quantiles`` tail fractions."""
        alpha = _check_alpha(alpha)
        if self._parts is None:
            batch = tensordict.batch_size
            flat = tensordict.reshape(-1) if len(batch) != 1 else tensordict
            tau, w = self._tail(flat.batch_size, self._like(flat), alpha)
            z = self._floor(self._generic(flat, self.cost_network_params, tau, detach=detach_params))
            return (w.expand(z.shape[0], -1, -1) * z).sum(-2).reshape(*batch, z.shape[-1])
        p = self._parts.params(self.cost_network_params, detach=detach_params)
        features = self._parts.features(p, *self._inputs(tensordict))
        tau, w = self._tail(features.shape[:-1], features, alpha)
        return self._cvar(p, features, tau, w)

    def _terms_fast(self, tensordict: TensorDictBase):
        parts = self._parts
        p = parts.params(self.cost_network_params)
        features = parts.features(p, *self._inputs(tensordict))
        batch = features.shape[:-1]
        tau, _ = self._draw(batch, self.num_quantiles, features, "online")
        tau_next, target_weight = self._draw(batch, self.num_target_quantiles, features, "target")
        z = parts.quantiles(p, features, tau)  # [n, N, M]
        with torch.no_grad():
            pt = parts.params(self.target_cost_network_params)
            next_td = tensordict.get("next")
            next_z = self._floor(parts.quantiles(pt, parts.features(pt, *self._inputs(next_td)), tau_next))
            target = self._target(tensordict, z, next_z)
        return z, target, tau, target_weight, p, features

    def _terms_generic(self, tensordict: TensorDictBase):
        like = self._like(tensordict)
        batch = tensordict.batch_size
        tau, _ = self._draw(batch, self.num_quantiles, like, "online")
        tau_next, target_weight = self._draw(batch, self.num_target_quantiles, like, "target")
        z = self._generic(tensordict, self.cost_network_params, tau)
        with torch.no_grad():
            next_z = self._floor(self._generic(tensordict.get("next"), self.target_cost_network_params, tau_next))
            target = self._target(tensordict, z, next_z)
        return z, target, tau, target_weight

    def _target(self, tensordict, z, next_z):
        cost = self._cost(tensordict, z[:, 0]).unsqueeze(-2)  # [n, 1, M]
        not_done = self._not_done(tensordict, z).unsqueeze(-2)
        return cost + self.gamma * not_done * next_z  # [n, N', M]

    def _finish(self, z, target, tau, target_weight):
        if tau.shape[0] != z.shape[0]:
            tau = tau.expand(z.shape[0], -1)
            if target_weight is not None:
                target_weight = target_weight.expand(z.shape[0], -1)
        per = self._quantile_loss(z, target, tau, target_weight).sum(-1)  # [n]
        stats = {"cost_value": z.detach().mean(), "cost_target": target.mean()}
        return {"loss_cost": per}, stats

    def terms(self, tensordict: TensorDictBase):
        if self._parts is None:
            return self._finish(*self._terms_generic(tensordict))
        return self._finish(*self._terms_fast(tensordict)[:4])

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

    def terms_and_risks(self, tensordict: TensorDictBase, policy_action: torch.Tensor, alpha: float):
        alpha = _check_alpha(alpha)
        if self._parts is None:
            z, target, tau, target_weight = self._terms_generic(tensordict)
            losses, stats = self._finish(z, target, tau, target_weight)
            tau_tail, w = self._tail(tensordict.batch_size, z, alpha)
            params = self.cost_network_params
            with torch.no_grad():
                risk_buffer = (w * self._floor(self._generic(tensordict, params, tau_tail))).sum(-2)
            risk_pi = (w * self._floor(self._generic(tensordict, params, tau_tail, policy_action, True))).sum(-2)
            return losses, stats, risk_buffer, risk_pi
        z, target, tau, target_weight, p, features = self._terms_fast(tensordict)
        losses, stats = self._finish(z, target, tau, target_weight)
        detached = tuple([t.detach() for t in group] for group in p)
        tau, w = self._tail(features.shape[:-1], features, alpha)
        with torch.no_grad():
            embedding = self._parts.embed(detached, tau)  # shared by both estimates
            risk_buffer = self._cvar(detached, features.detach(), tau, w, embedding)
        pi_features = self._parts.features(detached, *self._inputs(tensordict, policy_action))
        risk_pi = self._cvar(detached, pi_features, tau, w, embedding)
        return losses, stats, risk_buffer, risk_pi

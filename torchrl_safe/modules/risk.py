r"""CVaR estimators of a cost-return distribution (definition 3.2).

For a cost :math:`C` (larger is worse) the conditional value-at-risk at risk level
:math:`\alpha \in (0, 1]` is the mean of the worst :math:`\alpha`-fraction of outcomes,

.. math:: \mathrm{CVaR}_\alpha(C) = \mathbb{E}_{\tau \sim U([1-\alpha, 1])}\big[F_C^{-1}(\tau)\big],

so :math:`\alpha = 1` gives the mean and :math:`\alpha \to 0` the worst case.

* :func:`gaussian_cvar` / :class:`GaussianCVaR`: the closed form for
  :math:`C \sim \mathcal N(Q, V)` (eq 3.4),
  :math:`\Gamma = Q + \alpha^{-1}\phi(\Phi^{-1}(\alpha))\sqrt{V}`.
* :func:`cvar_fractions` / :func:`quantile_cvar` / :class:`QuantileCVaR`: the sample mean of
  quantile values at :math:`K` fractions :math:`\tilde\tau_k \sim U([1-\alpha, 1])` (eq 4.4).
  Algorithm 2 (line 9) of the text writes :math:`U([\alpha, 1])`; eq 4.4 and the published
  code use :math:`1 - \alpha`, which is the one that gives the mean at :math:`\alpha = 1`.
"""

from __future__ import annotations

import functools
import math
from typing import Callable, Sequence

import torch
from torch import nn


def _check_alpha(alpha: float) -> float:
    alpha = float(alpha)
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"alpha={alpha} is not allowed: the risk level must lie in (0, 1].")
    return alpha


@functools.lru_cache(maxsize=64)
def gaussian_cvar_coefficient(alpha: float) -> float:
    r""":math:`\alpha^{-1}\phi(\Phi^{-1}(\alpha))`, the number of standard deviations the CVaR lies above the mean.

    Exactly 0 at :math:`\alpha = 1`, and :math:`\approx 1.755` at :math:`\alpha = 0.1`.
    """
    alpha = _check_alpha(alpha)
    if alpha == 1.0:
        return 0.0
    z = math.sqrt(2.0) * torch.special.erfinv(torch.tensor(2.0 * alpha - 1.0, dtype=torch.float64)).item()
    return math.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi) / alpha


def gaussian_cvar(mean: torch.Tensor, variance: torch.Tensor, alpha: float) -> torch.Tensor:
    r"""Eq 3.4: :math:`\mathrm{CVaR}_\alpha` of :math:`\mathcal N(\text{mean}, \text{variance})`, upper tail.

    ``variance`` is clamped at 0 before the square root; the gradient of the square root
    is kept finite at zero variance by a tiny floor (1e-12).
    """
    coef = gaussian_cvar_coefficient(alpha)
    if coef == 0.0:
        return mean
    return mean + coef * variance.clamp_min(1e-12).sqrt()


class GaussianCVaR(nn.Module):
    """Module form of :func:`gaussian_cvar` at a fixed ``alpha``: ``forward(mean, variance)``."""

    def __init__(self, alpha: float):
        super().__init__()
        self.alpha = _check_alpha(alpha)
        self.coefficient = gaussian_cvar_coefficient(alpha)

    def forward(self, mean: torch.Tensor, variance: torch.Tensor) -> torch.Tensor:
        if self.coefficient == 0.0:
            return mean
        return mean + self.coefficient * variance.clamp_min(1e-12).sqrt()

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}"


def cvar_fractions(
    alpha: float,
    shape: Sequence[int],
    generator: torch.Generator | None = None,
    device=None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    r"""``shape`` i.i.d. fractions :math:`\tilde\tau \sim U([1-\alpha, 1])` (eq 4.4)."""
    alpha = _check_alpha(alpha)
    u = torch.rand(tuple(shape), generator=generator, device=device, dtype=dtype)
    return (1.0 - alpha) + alpha * u


def quantile_cvar(quantiles: torch.Tensor, dim: int = -1) -> torch.Tensor:
    r"""Eq 4.4: the sample mean :math:`\frac1K\sum_k C^{\tilde\tau_k}` over ``dim``.

    ``quantiles`` are quantile values at fractions drawn by :func:`cvar_fractions` (any
    i.i.d. draw from :math:`U([1-\alpha, 1])` makes this an unbiased CVaR estimate).
    """
    return quantiles.mean(dim)


class QuantileCVaR(nn.Module):
    r"""Eq 4.4 as a module: draw ``num_samples`` tail fractions, evaluate a quantile function, average.

    ``forward(quantile_fn, batch_shape)`` calls ``quantile_fn(tau)`` with ``tau`` shaped
    ``[*batch_shape, K]`` in :math:`[1-\alpha, 1]`; ``quantile_fn`` returns quantile values
    shaped ``[*batch_shape, K, *event]``, and the result is their mean over ``K``.

    Args:
        alpha: the risk level in (0, 1].
        num_samples: :math:`K`, the number of fractions.
    """

    def __init__(self, alpha: float, num_samples: int = 20):
        super().__init__()
        if int(num_samples) < 1:
            raise ValueError(f"num_samples={num_samples} is not allowed: it must be >= 1.")
        self.alpha = _check_alpha(alpha)
        self.num_samples = int(num_samples)

    def forward(
        self,
        quantile_fn: Callable[[torch.Tensor], torch.Tensor],
        batch_shape: Sequence[int] = (),
        generator: torch.Generator | None = None,
        device=None,
    ) -> torch.Tensor:
        tau = cvar_fractions(self.alpha, (*batch_shape, self.num_samples), generator=generator, device=device)
        return quantile_cvar(quantile_fn(tau), dim=len(batch_shape))

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}, num_samples={self.num_samples}"

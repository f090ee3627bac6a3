r"""Log-probabilities of tanh-squashed Gaussian actions.

For :math:`a = m + h\,\tanh(u)`, :math:`u \sim \mathcal N(\mu, \sigma^2)` with
:math:`m = (\text{high} + \text{low})/2`, :math:`h = (\text{high} - \text{low})/2`, the density of
an action :math:`a` (per dimension, summed over the action dimensions) is

.. math::
    \log \pi(a) = \log \mathcal N(u; \mu, \sigma^2) - \log(1 - \tanh^2 u) - \log h,
    \qquad u = \operatorname{atanh}\big((a - m)/h\big).

When the action was sampled by this distribution the pre-tanh value :math:`u` is known and the
formula is evaluated at it exactly (:func:`tanh_normal_sample`). For an action sampled by another
policy (the guide's action scored by the student, or the reverse) :math:`u` is recovered with
``atanh`` of the rescaled action clipped to :math:`[-1 + \epsilon, 1 - \epsilon]`, so that actions
saturated at the bounds give a finite value (:func:`tanh_normal_log_prob`). The published SaGui
code scored squashed actions as if they were pre-tanh samples; these functions do the
change of variables.
"""

from __future__ import annotations

import math

import torch

_LOG2 = math.log(2.0)


def _log1m_tanh2(u: torch.Tensor) -> torch.Tensor:
    r"""Stable :math:`\log(1 - \tanh^2 u) = 2(\log 2 - u - \mathrm{softplus}(-2u))`."""
    return 2.0 * (_LOG2 - u - torch.nn.functional.softplus(-2.0 * u))


def _normal_log_prob(u, loc, scale):
    return -0.5 * ((u - loc) / scale).pow(2) - scale.log() - 0.5 * math.log(2 * math.pi)


def _half_range(low, high, like):
    low = torch.as_tensor(low, dtype=like.dtype, device=like.device)
    high = torch.as_tensor(high, dtype=like.dtype, device=like.device)
    return (high + low) / 2, (high - low) / 2


def tanh_normal_log_prob_pre_tanh(u, loc, scale, low=-1.0, high=1.0) -> torch.Tensor:
    """Log-density of the squashed action made from the pre-tanh value ``u``, ``[*B, 1]``."""
    _, half = _half_range(low, high, u)
    per_dim = _normal_log_prob(u, loc, scale) - _log1m_tanh2(u) - half.log()
    return per_dim.sum(-1, keepdim=True)


def tanh_normal_log_prob(action, loc, scale, low=-1.0, high=1.0, eps: float = 1e-6) -> torch.Tensor:
    r"""Log-density of a given squashed ``action`` ``[*B, A]`` under the tanh-normal, ``[*B, 1]``.

    ``eps`` clips the rescaled action into :math:`(-1, 1)` before ``atanh``.
    """
    mid, half = _half_range(low, high, action)
    y = ((action - mid) / half).clamp(-1.0 + eps, 1.0 - eps)
    u = torch.atanh(y)
    return tanh_normal_log_prob_pre_tanh(u, loc, scale, low, high)


def tanh_normal_sample(loc, scale, low=-1.0, high=1.0, deterministic: bool = False):
    """Draw ``(action, log_prob)`` with the log-prob of the exact pre-tanh sample.

    ``deterministic`` gives the squashed mean ``tanh(loc)`` (torchrl's deterministic sample).
    """
    u = loc if deterministic else loc + scale * torch.randn_like(loc)
    mid, half = _half_range(low, high, u)
    action = mid + half * torch.tanh(u)
    return action, tanh_normal_log_prob_pre_tanh(u, loc, scale, low, high)

"""The CMDP conventions every torchrl-safe piece relies on.

* The per-step cost lives at ``("next", "cost")``: float32, shaped like the reward,
  ``[*B, 1]`` for one constraint and ``[*B, M]`` for ``M`` constraints. Envs declare it
  in their observation spec (as torchrl's ``SafetyGymnasiumWrapper`` does), so that
  reward-only tools (``RewardSum``, ``env.reward_key``) are unaffected by it.
* Episode sums come from :class:`~torchrl_safe.transforms.EpisodeCost`, written at
  ``"episode_cost"`` (undiscounted) and, optionally, ``"episode_discounted_cost"``.
* Every safety weight, cost limit and risk measure broadcasts over the last (constraint)
  dimension, so ``M`` constraints need no change of API.
"""

from __future__ import annotations

import math

import torch

COST_KEY = "cost"
EPISODE_COST_KEY = "episode_cost"
EPISODE_DISCOUNTED_COST_KEY = "episode_discounted_cost"


def discounted_cost_limit(cost_limit, gamma: float, horizon: int):
    r"""Per-step discounted cost limit of section 2.2 (below eq 2.4).

    .. math::
        \bar d = \frac{(1 - \gamma^{T}) \, d}{(1 - \gamma) \, T}

    It assumes the episode budget ``d`` is spent evenly, ``d / T`` per step, over ``T``
    steps; the discounted value of that stream is then the target of a discounted cost
    critic. ``gamma = 1`` gives the undiscounted ``d / T`` limit.

    Args:
        cost_limit: the episode cost limit ``d`` (float, or a tensor with one entry
            per constraint).
        gamma: the discount factor, in (0, 1].
        horizon: the maximal episode length ``T`` (> 0).
    """
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma={gamma} is not allowed: it must lie in (0, 1].")
    if horizon <= 0:
        raise ValueError(f"horizon={horizon} is not allowed: it must be a positive integer.")
    if gamma == 1.0:
        factor = 1.0 / horizon
    else:
        factor = (1.0 - gamma**horizon) / ((1.0 - gamma) * horizon)
    if isinstance(cost_limit, torch.Tensor):
        return cost_limit * factor
    if not math.isfinite(float(cost_limit)):
        raise ValueError(f"cost_limit={cost_limit} is not allowed: it must be finite.")
    return float(cost_limit) * factor

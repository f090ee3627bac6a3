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


LIMIT_MODES = ("initial", "state_average")


def discounted_cost_limit(cost_limit, gamma: float, horizon: int, mode: str = "initial"):
    r"""Per-step discounted cost limit :math:`\bar d` of section 2.2 (below eq 2.4).

    Both modes assume the episode budget ``d`` is spent evenly, ``d / T`` per step over ``T``
    steps, and return the discounted cost-return of that stream, which a discounted cost
    critic is then held to:

    * ``"initial"`` (the dissertation's formula) -- its value from the first step,

      .. math:: \bar d = \frac{(1 - \gamma^{T}) \, d}{(1 - \gamma) \, T};

    * ``"state_average"`` -- its value averaged over the ``T`` states of the episode,

      .. math:: \bar d = \frac{d}{T (1 - \gamma)}
                \Big(1 - \frac{\gamma (1 - \gamma^{T})}{T (1 - \gamma)}\Big),

      which is what the buffer-averaged constraint of eq 2.9 / 3.14 actually compares with
      when the critic sees the time step (e.g. the Spy game's mission counter). For long
      episodes the two agree (``T = 1000``, ``gamma = 0.99``: 0.100 d vs 0.090 d); for the
      Spy game (``T = 100``, ``gamma = 0.99``) they are 0.634 d and 0.372 d, so a constant-action
      policy held to the first would spend about 1.7 d per episode.

    ``gamma = 1`` (the limits as gamma -> 1) gives ``d`` and ``d (T + 1) / (2 T)``.

    Args:
        cost_limit: the episode cost limit ``d`` (float, or a tensor with one entry
            per constraint).
        gamma: the discount factor, in (0, 1].
        horizon: the maximal episode length ``T`` (> 0).
        mode: ``"initial"`` or ``"state_average"``.
    """
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma={gamma} is not allowed: it must lie in (0, 1].")
    if horizon <= 0:
        raise ValueError(f"horizon={horizon} is not allowed: it must be a positive integer.")
    if mode not in LIMIT_MODES:
        raise ValueError(f"mode={mode!r} is not allowed; allowed: {', '.join(LIMIT_MODES)}.")
    T = horizon
    if mode == "initial":
        factor = 1.0 if gamma == 1.0 else (1.0 - gamma**T) / ((1.0 - gamma) * T)
    elif gamma == 1.0:
        factor = (T + 1) / (2.0 * T)
    else:
        factor = (1.0 - gamma * (1.0 - gamma**T) / (T * (1.0 - gamma))) / (T * (1.0 - gamma))
    if isinstance(cost_limit, torch.Tensor):
        return cost_limit * factor
    if not math.isfinite(float(cost_limit)):
        raise ValueError(f"cost_limit={cost_limit} is not allowed: it must be finite.")
    return float(cost_limit) * factor

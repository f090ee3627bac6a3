r"""Running episode cost: the cost counterpart of torchrl's ``RewardSum``."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_safe.conventions import COST_KEY, EPISODE_COST_KEY, EPISODE_DISCOUNTED_COST_KEY

_DISCOUNT_KEY = "episode_cost_discount"


def _reset_mask(tensordict: TensorDictBase | None, batch_size) -> torch.Tensor | None:
    """The ``_reset`` mask of a (partial) reset, shaped like the batch, or None for a full reset."""
    if tensordict is None:
        return None
    reset = tensordict.get("_reset", None)
    if reset is None:
        return None
    if reset.ndim > len(batch_size):
        reset = reset.flatten(len(batch_size), -1).any(-1)
    return reset


class EpisodeCost(Transform):
    r"""Accumulates the per-step cost of each episode.

    Writes the undiscounted running sum :math:`\sum_{t' \le t} c_{t'}` at ``"episode_cost"``
    and, if ``gamma`` is given, the discounted one :math:`\sum_{t' \le t} \gamma^{t'} c_{t'}`
    at ``"episode_discounted_cost"`` (with the running factor :math:`\gamma^t` kept at
    ``"episode_cost_discount"``). Sums are shaped like the cost (``[*B, M]``), declared in
    the observation spec and reset to zero for exactly the worlds a (partial) reset
    restarts, so the transform is correct for batched envs with asynchronous episodes.

    Args:
        in_key: the per-step cost entry (``"cost"``).
        out_key: the episode sum entry (``"episode_cost"``).
        gamma: if set, also track the discounted episode cost.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_safe.envs import make_env
        >>> env = TransformedEnv(make_env("spy_unimodal", batch_size=2), EpisodeCost())
        >>> td = env.rollout(3)
        >>> td["next", "episode_cost"].shape
        torch.Size([2, 3, 1])
    """

    def __init__(self, in_key=COST_KEY, out_key=EPISODE_COST_KEY, gamma: float | None = None):
        if gamma is not None and not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma={gamma} is not allowed: it must lie in (0, 1] or be None.")
        out_keys = [out_key] + ([EPISODE_DISCOUNTED_COST_KEY, _DISCOUNT_KEY] if gamma is not None else [])
        super().__init__(in_keys=[in_key], out_keys=out_keys)
        self.gamma = gamma

    # -- specs ---------------------------------------------------------------------
    def _cost_spec(self, observation_spec: Composite):
        spec = observation_spec.get(self.in_keys[0], None)
        if spec is None:
            raise KeyError(
                f"EpisodeCost: the env declares no {self.in_keys[0]!r} entry; "
                "wrap a SafetyGymnasiumWrapper env with SafetyGymnasiumCostAdapter first."
            )
        return spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        cost_spec = self._cost_spec(observation_spec)
        shape, device = cost_spec.shape, cost_spec.device
        observation_spec[self.out_keys[0]] = Unbounded(shape=shape, dtype=cost_spec.dtype, device=device)
        if self.gamma is not None:
            observation_spec[self.out_keys[1]] = Unbounded(shape=shape, dtype=cost_spec.dtype, device=device)
            observation_spec[self.out_keys[2]] = Unbounded(shape=shape, dtype=cost_spec.dtype, device=device)
        return observation_spec

    # -- reset / step --------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        cost = tensordict_reset.get(self.in_keys[0])
        mask = _reset_mask(tensordict, tensordict_reset.batch_size)
        fresh = {self.out_keys[0]: torch.zeros_like(cost)}
        if self.gamma is not None:
            fresh[self.out_keys[1]] = torch.zeros_like(cost)
            fresh[self.out_keys[2]] = torch.ones_like(cost)
        for key, value in fresh.items():
            previous = None if mask is None else tensordict.get(key, None)
            if previous is not None:
                keep = ~mask.reshape(*mask.shape, *([1] * (cost.ndim - mask.ndim)))
                value = torch.where(keep, previous, value)
            tensordict_reset.set(key, value)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        cost = next_tensordict.get(self.in_keys[0])
        total = tensordict.get(self.out_keys[0], None)
        next_tensordict.set(self.out_keys[0], cost if total is None else total + cost)
        if self.gamma is not None:
            discount = tensordict.get(self.out_keys[2], None)
            if discount is None:
                discount = torch.ones_like(cost)
            discounted = tensordict.get(self.out_keys[1], None)
            step = discount * cost
            next_tensordict.set(self.out_keys[1], step if discounted is None else discounted + step)
            next_tensordict.set(self.out_keys[2], discount * self.gamma)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(
            "EpisodeCost runs inside an env (TransformedEnv); it has no offline mode."
        )

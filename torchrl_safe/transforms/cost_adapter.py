"""Adapt third-party cost entries to the torchrl-safe convention (float32, reward-shaped)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_safe.conventions import COST_KEY


class SafetyGymnasiumCostAdapter(Transform):
    """Reshape and cast a wrapper's cost to ``float32`` ``[*B, 1]`` at ``"cost"``.

    torchrl's ``SafetyGymnasiumWrapper`` writes the per-step cost as float64 of shape
    ``[*B]``; this transform turns it into the reward-shaped float32 entry that every
    torchrl-safe loss and transform reads, so no special case is needed downstream.

    Args:
        in_key: the wrapper's cost entry (``"cost"``).
        out_key: where the adapted cost is written (``"cost"``, in place).
    """

    def __init__(self, in_key=COST_KEY, out_key=COST_KEY):
        super().__init__(in_keys=[in_key], out_keys=[out_key])

    def _adapt(self, cost: torch.Tensor, batch_size) -> torch.Tensor:
        cost = cost.to(torch.float32)
        if cost.shape == tuple(batch_size):
            cost = cost.unsqueeze(-1)
        return cost

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        cost = next_tensordict.get(self.in_keys[0], None)
        if cost is not None:
            next_tensordict.set(self.out_keys[0], self._adapt(cost, next_tensordict.batch_size))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        cost = tensordict_reset.get(self.in_keys[0], None)
        if cost is None:
            cost = torch.zeros(tensordict_reset.batch_size, device=tensordict_reset.device)
        tensordict_reset.set(self.out_keys[0], self._adapt(cost, tensordict_reset.batch_size))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec.get(self.in_keys[0], None)
        batch = observation_spec.shape
        shape = (*batch, 1) if spec is None or spec.shape == batch else spec.shape
        if spec is not None and self.in_keys[0] != self.out_keys[0]:
            del observation_spec[self.in_keys[0]]
        observation_spec[self.out_keys[0]] = Unbounded(shape=shape, dtype=torch.float32, device=observation_spec.device)
        return observation_spec

"""Reward-free CMDPs: drop the env reward (SAC-Lag-RF of section 6.4.1, and any r = 0 baseline)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform


class RewardFree(Transform):
    r"""Replaces the reward by zeros, :math:`r(s, a) = 0` for every transition (section 6.4.1).

    The reward spec is kept, so losses and collectors see an ordinary reward entry. Put it
    before a transform that adds an intrinsic reward (e.g. ``KNNIntrinsicReward(add_to_reward=True)``)
    to train on the intrinsic reward alone.

    Args:
        reward_key: the reward entry to zero (``"reward"``).
    """

    def __init__(self, reward_key="reward"):
        super().__init__(in_keys=[reward_key], out_keys=[reward_key])

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        reward = next_tensordict.get(self.in_keys[0], None)
        if reward is not None:
            next_tensordict.set(self.out_keys[0], torch.zeros_like(reward))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Zero ``("next", reward_key)`` of stored transitions."""
        nxt = tensordict.get("next", None)
        if nxt is not None:
            self._call(nxt)
        return tensordict

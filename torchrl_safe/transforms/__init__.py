"""Transforms: cost tracking and adapters (later: safety mapping, intrinsic rewards)."""

from torchrl_safe.transforms.cost_adapter import SafetyGymnasiumCostAdapter
from torchrl_safe.transforms.episode_cost import EpisodeCost
from torchrl_safe.transforms.knn_reward import INTRINSIC_REWARD_KEY, KNNIntrinsicReward
from torchrl_safe.transforms.reward_free import RewardFree

__all__ = ["EpisodeCost", "SafetyGymnasiumCostAdapter", "INTRINSIC_REWARD_KEY", "KNNIntrinsicReward", "RewardFree"]

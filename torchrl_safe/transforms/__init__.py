"""Transforms: cost tracking and adapters (later: safety mapping, intrinsic rewards)."""

from torchrl_safe.transforms.cost_adapter import SafetyGymnasiumCostAdapter
from torchrl_safe.transforms.displacement_reward import DisplacementReward
from torchrl_safe.transforms.episode_cost import EpisodeCost
from torchrl_safe.transforms.safety_mapping import SafetyMapping

__all__ = ["DisplacementReward", "EpisodeCost", "SafetyGymnasiumCostAdapter", "SafetyMapping"]

"""Transforms: cost tracking and adapters (later: safety mapping, intrinsic rewards)."""

from torchrl_safe.transforms.cost_adapter import SafetyGymnasiumCostAdapter
from torchrl_safe.transforms.episode_cost import EpisodeCost

__all__ = ["EpisodeCost", "SafetyGymnasiumCostAdapter"]

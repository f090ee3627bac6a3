"""Transforms: input normalisation from bounds, cost tracking and adapters, safety mapping, displacement and k-NN rewards,
and the look-ahead switch's intervention cost."""

from torchrl_safe.transforms.bounds_norm import ObservationBoundsNorm
from torchrl_safe.transforms.cost_adapter import SafetyGymnasiumCostAdapter
from torchrl_safe.transforms.displacement_reward import DisplacementReward
from torchrl_safe.transforms.episode_cost import EpisodeCost
from torchrl_safe.transforms.intervention_cost import InterventionCost
from torchrl_safe.transforms.knn_reward import INTRINSIC_REWARD_KEY, KNN_STATE_KEY, BatchKNNReward, KNNIntrinsicReward
from torchrl_safe.transforms.reward_free import RewardFree
from torchrl_safe.transforms.safety_mapping import SafetyMapping, observation_parts

__all__ = [
    "INTRINSIC_REWARD_KEY",
    "KNN_STATE_KEY",
    "BatchKNNReward",
    "DisplacementReward",
    "EpisodeCost",
    "InterventionCost",
    "KNNIntrinsicReward",
    "ObservationBoundsNorm",
    "RewardFree",
    "SafetyGymnasiumCostAdapter",
    "SafetyMapping",
    "observation_parts",
]

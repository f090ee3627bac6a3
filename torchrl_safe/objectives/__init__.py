"""Loss modules: cost critics, WCSAC / SAC-Lag (later: distillation, CEM)."""

from torchrl_safe.objectives.cost_critic import CostCriticLoss, ExpectedCostLoss
from torchrl_safe.objectives.wcsac import SACLagLoss, WCSACLoss

__all__ = ["CostCriticLoss", "ExpectedCostLoss", "SACLagLoss", "WCSACLoss"]

# Chapter 6: CEM and MEPOL with the k-NN trust region.
from torchrl_safe.objectives.cem import (  # noqa: E402
    CHAPTER_6_COMMON,
    TABLE_6_1,
    CEMLoss,
    KNNTrustRegion,
    MEPOLLoss,
    mean_episode_cost,
)

__all__ += ["CHAPTER_6_COMMON", "TABLE_6_1", "CEMLoss", "KNNTrustRegion", "MEPOLLoss", "mean_episode_cost"]

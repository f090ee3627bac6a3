"""Loss modules: cost critics, WCSAC / SAC-Lag (later: distillation, CEM)."""

from torchrl_safe.objectives.cost_critic import CostCriticLoss, ExpectedCostLoss
from torchrl_safe.objectives.wcsac import SACLagLoss, WCSACLoss

__all__ = ["CostCriticLoss", "ExpectedCostLoss", "SACLagLoss", "WCSACLoss"]

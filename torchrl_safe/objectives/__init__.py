"""Loss modules: cost critics, WCSAC / SAC-Lag (later: distillation, CEM)."""

from torchrl_safe.objectives.cost_critic import CostCriticLoss, ExpectedCostLoss
from torchrl_safe.objectives.distillation import DistillationLoss
from torchrl_safe.objectives.wcsac import SACLagLoss, WCSACLoss

__all__ = ["CostCriticLoss", "DistillationLoss", "ExpectedCostLoss", "SACLagLoss", "WCSACLoss"]

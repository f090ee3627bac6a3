"""Loss modules: cost critics, WCSAC / SAC-Lag (later: distillation, CEM)."""

from torchrl_safe.objectives.builders import CRITICS, make_cost_critic, split_critic_config
from torchrl_safe.objectives.cost_critic import CostCriticLoss, ExpectedCostLoss
from torchrl_safe.objectives.gaussian_cost_critic import GaussianCostLoss
from torchrl_safe.objectives.quantile_cost_critic import QuantileCostLoss, huber_quantile_loss
from torchrl_safe.objectives.wcsac import SACLagLoss, WCSACLoss

__all__ = [
    "CRITICS",
    "CostCriticLoss",
    "ExpectedCostLoss",
    "GaussianCostLoss",
    "QuantileCostLoss",
    "SACLagLoss",
    "WCSACLoss",
    "huber_quantile_loss",
    "make_cost_critic",
    "split_critic_config",
]

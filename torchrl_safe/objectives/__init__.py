"""Loss modules: cost critics (expected, Gaussian, IQN), WCSAC / SAC-Lag, PPO-Lag, CPO, KL-to-guide distillation, CEM / MEPOL."""

from torchrl_safe.objectives.builders import CRITICS, make_cost_critic, split_critic_config
from torchrl_safe.objectives.cem import (
    CHAPTER_6_COMMON,
    TABLE_6_1,
    CEMLoss,
    KNNTrustRegion,
    MEPOLLoss,
    mean_episode_cost,
)
from torchrl_safe.objectives.cost_critic import CostCriticLoss, ExpectedCostLoss
from torchrl_safe.objectives.cpo import CPOLoss, CPOUpdater, conjugate_gradient, cpo_step
from torchrl_safe.objectives.distillation import DistillationLoss
from torchrl_safe.objectives.gaussian_cost_critic import GaussianCostLoss
from torchrl_safe.objectives.ppo_lag import PPOLagLoss
from torchrl_safe.objectives.soft_update import FusedSoftUpdate
from torchrl_safe.objectives.quantile_cost_critic import QuantileCostLoss, huber_quantile_loss
from torchrl_safe.objectives.wcsac import SACLagLoss, WCSACLoss
from torchrl_safe.objectives.vectorized import VectorizedWCSAC  # noqa: E402  (imports wcsac)
from torchrl_safe.objectives.vectorized_distillation import VectorizedDistillation  # noqa: E402

__all__ = [
    "CHAPTER_6_COMMON",
    "CRITICS",
    "TABLE_6_1",
    "CEMLoss",
    "CPOLoss",
    "CPOUpdater",
    "CostCriticLoss",
    "DistillationLoss",
    "ExpectedCostLoss",
    "FusedSoftUpdate",
    "GaussianCostLoss",
    "KNNTrustRegion",
    "MEPOLLoss",
    "PPOLagLoss",
    "QuantileCostLoss",
    "SACLagLoss",
    "VectorizedDistillation",
    "VectorizedWCSAC",
    "WCSACLoss",
    "conjugate_gradient",
    "cpo_step",
    "huber_quantile_loss",
    "make_cost_critic",
    "mean_episode_cost",
    "split_critic_config",
]

"""Networks, policy files and risk measures."""

from torchrl_safe.modules.cost_networks import GaussianCostNetwork, build_gaussian_cost_critic
from torchrl_safe.modules.gaussian_actor import (  # registers policy kind "gaussian"
    GAUSSIAN_POLICY_KIND,
    build_gaussian_actor,
)
from torchrl_safe.modules.networks import (
    ClampedGaussianParams,
    build_state_action_critic,
    build_tanh_normal_actor,
)
from torchrl_safe.modules.policy_io import load_critic, load_policy, register_policy_kind, save_policy
from torchrl_safe.modules.quantile_network import (
    CosineQuantileEmbedding,
    QuantileCostNetwork,
    build_quantile_cost_critic,
)
from torchrl_safe.modules.sampling_policy import TanhNormalSampler, collection_policy
from torchrl_safe.modules.risk import (
    GaussianCVaR,
    QuantileCVaR,
    cvar_fractions,
    gaussian_cvar,
    gaussian_cvar_coefficient,
    quantile_cvar,
)

__all__ = [
    "GAUSSIAN_POLICY_KIND",
    "ClampedGaussianParams",
    "CosineQuantileEmbedding",
    "GaussianCVaR",
    "GaussianCostNetwork",
    "QuantileCVaR",
    "QuantileCostNetwork",
    "TanhNormalSampler",
    "build_gaussian_actor",
    "build_gaussian_cost_critic",
    "build_quantile_cost_critic",
    "build_state_action_critic",
    "build_tanh_normal_actor",
    "collection_policy",
    "cvar_fractions",
    "gaussian_cvar",
    "gaussian_cvar_coefficient",
    "load_critic",
    "load_policy",
    "quantile_cvar",
    "register_policy_kind",
    "save_policy",
]

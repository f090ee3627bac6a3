"""Networks, policy files and risk measures."""

from torchrl_safe.modules.networks import (
    ClampedGaussianParams,
    build_state_action_critic,
    build_tanh_normal_actor,
)
from torchrl_safe.modules.policy_io import load_policy, register_policy_kind, save_policy
from torchrl_safe.modules.gaussian_actor import (  # registers policy kind "gaussian"
    GAUSSIAN_POLICY_KIND,
    build_gaussian_actor,
)

__all__ = [
    "ClampedGaussianParams",
    "GAUSSIAN_POLICY_KIND",
    "build_gaussian_actor",
    "build_state_action_critic",
    "build_tanh_normal_actor",
    "load_policy",
    "register_policy_kind",
    "save_policy",
]

"""Networks, policy files and risk measures."""

from torchrl_safe.modules.networks import (
    ClampedGaussianParams,
    build_state_action_critic,
    build_tanh_normal_actor,
)
from torchrl_safe.modules.policy_io import load_policy, register_policy_kind, save_policy

__all__ = [
    "ClampedGaussianParams",
    "build_state_action_critic",
    "build_tanh_normal_actor",
    "load_policy",
    "register_policy_kind",
    "save_policy",
]

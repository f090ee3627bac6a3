"""CMDPs as native batched TorchRL envs, and the factory that names them."""

from torchrl_safe.envs.registry import available_envs, env_entry, make_env, register_env

# Importing an env module registers its names.
from torchrl_safe.envs import spy  # noqa: F401  (spy_unimodal, spy_bimodal)
from torchrl_safe.envs import navigation  # noqa: F401  (pointgoal, carbutton, static, dynamic, sagui_*, ...)
from torchrl_safe.envs import basicnav, classic_control  # noqa: F401  (basicnav, mountaincar, cartpole)
from torchrl_safe.envs.basicnav import BasicNavEnv
from torchrl_safe.envs.classic_control import ConstrainedCartPoleEnv, ConstrainedMountainCarEnv
from torchrl_safe.envs.navigation import NavConfig, NavigationEnv
from torchrl_safe.envs.spy import SpyEnv

__all__ = [
    "available_envs",
    "env_entry",
    "make_env",
    "register_env",
    "BasicNavEnv",
    "ConstrainedCartPoleEnv",
    "ConstrainedMountainCarEnv",
    "NavConfig",
    "NavigationEnv",
    "SpyEnv",
]

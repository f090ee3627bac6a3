"""CMDPs as native batched TorchRL envs, and the factory that names them."""

from torchrl_safe.envs.registry import available_envs, env_entry, make_env, register_env

# Importing an env module registers its names.
from torchrl_safe.envs import spy  # noqa: F401  (registers spy_unimodal, spy_bimodal)
from torchrl_safe.envs.spy import SpyEnv

__all__ = ["available_envs", "env_entry", "make_env", "register_env", "SpyEnv"]

# Chapter 6's illustrative CMDPs: basicnav, mountaincar, cartpole.
from torchrl_safe.envs import basicnav, classic_control  # noqa: E402,F401
from torchrl_safe.envs.basicnav import BasicNavEnv  # noqa: E402
from torchrl_safe.envs.classic_control import ConstrainedCartPoleEnv, ConstrainedMountainCarEnv  # noqa: E402

__all__ += ["BasicNavEnv", "ConstrainedCartPoleEnv", "ConstrainedMountainCarEnv"]

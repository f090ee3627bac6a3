"""CMDPs as native batched TorchRL envs, and the factory that names them."""

from torchrl_safe.envs.registry import available_envs, env_entry, make_env, register_env

# Importing an env module registers its names.
from torchrl_safe.envs import spy  # noqa: F401  (registers spy_unimodal, spy_bimodal)
from torchrl_safe.envs.spy import SpyEnv
from torchrl_safe.envs import navigation  # noqa: F401  (registers pointgoal, carbutton, static, sagui_*, ...)
from torchrl_safe.envs.navigation import NavConfig, NavigationEnv

__all__ = ["available_envs", "env_entry", "make_env", "register_env", "SpyEnv", "NavConfig", "NavigationEnv"]

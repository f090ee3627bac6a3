"""The settings of chapter 4's on-policy baselines (``recipes/onpolicy.py``: PPO-Lagrangian and CPO).

:func:`validate_onpolicy_config` checks every setting before any work starts, raising
:class:`~torchrl_safe.training.config.ConfigError` with the setting, its value and what is allowed.
"""

from __future__ import annotations

from torchrl_safe.envs import available_envs
from torchrl_safe.objectives.ppo_lag import MULTIPLIERS, PENALTY_FORMS
from torchrl_safe.training.config import (
    ACTIVATIONS,
    LOGGERS,
    ConfigError,
    reject_nonfinite,
    require_bool,
    require_choice,
    require_cost_limit,
    require_device,
    require_int_list,
    require_number,
)
from torchrl_safe.training.schema import validate_env_overrides

ALGOS = ("ppo_lag", "cpo")


def validate_onpolicy_config(cfg) -> None:
    """Check every setting of ``recipes/onpolicy.py`` (raises :class:`ConfigError`)."""
    env_name = require_choice(cfg, "env.name", available_envs())
    algo = require_choice(cfg, "algo.name", ALGOS)
    require_choice(cfg, "logger.backend", LOGGERS)
    require_cost_limit(cfg, "cost_limit", allow_none=True)
    require_cost_limit(cfg, "env.cost_limit")
    require_number(cfg, "seed", low=0, integer=True)
    require_number(cfg, "epochs", low=1, integer=True)
    steps = require_number(cfg, "steps_per_epoch", low=1, integer=True)
    num_envs = require_number(cfg, "env.num_envs", low=1, integer=True)
    if steps % num_envs:
        raise ConfigError(f"steps_per_epoch={steps} is not allowed: it must be a multiple of env.num_envs={num_envs}.")
    if cfg["env"].get("eval_num_envs") is not None:
        require_number(cfg, "env.eval_num_envs", low=1, integer=True)
    require_number(cfg, "eval_episodes", low=1, integer=True)
    require_choice(cfg, "eval_exploration", ("deterministic", "random"))
    require_number(cfg, "eval_every_epochs", low=0, integer=True)
    require_number(cfg, "eval_episodes_during_training", low=1, integer=True)
    require_number(cfg, "checkpoint_every_epochs", low=0, integer=True)
    require_number(cfg, "threads", low=1, integer=True)
    require_bool(cfg, "resume")
    require_device(cfg)
    if cfg["algo"].get("hidden_sizes") is not None:
        require_int_list(cfg, "algo.hidden_sizes")
    else:
        require_int_list(cfg, "network.hidden_sizes")
    require_choice(cfg, "algo.activation", ACTIVATIONS)
    require_number(cfg, "algo.log_std_init", low=-20.0, high=2.0)
    for key in ("gamma", "cost_gamma"):
        require_number(cfg, f"algo.{key}", low=0.0, high=1.0, low_open=True)
    for key in ("lmbda", "cost_lmbda"):
        require_number(cfg, f"algo.{key}", low=0.0, high=1.0)
    require_number(cfg, "algo.target_kl", low=0.0, low_open=True)
    require_number(cfg, "algo.vf_lr", low=0.0, low_open=True)
    require_number(cfg, "algo.train_v_iters", low=0, integer=True)
    if algo == "ppo_lag":
        require_number(cfg, "algo.clip_epsilon", low=0.0, high=1.0, low_open=True)
        require_number(cfg, "algo.pi_lr", low=0.0, low_open=True)
        require_number(cfg, "algo.train_pi_iters", low=0, integer=True)
        require_number(cfg, "algo.kl_margin", low=0.0, low_open=True)
        require_number(cfg, "algo.entropy_coeff", low=0.0)
        require_number(cfg, "algo.penalty_init", low=0.0)
        require_number(cfg, "algo.penalty_lr", low=0.0)
        require_choice(cfg, "algo.multiplier", MULTIPLIERS)
        require_choice(cfg, "algo.penalty_form", PENALTY_FORMS)
    else:
        require_number(cfg, "algo.damping", low=0.0)
        require_number(cfg, "algo.cg_iters", low=1, integer=True)
        require_number(cfg, "algo.backtrack_coeff", low=0.0, high=1.0, low_open=True)
        require_number(cfg, "algo.backtrack_iters", low=1, integer=True)
    validate_env_overrides(env_name, cfg["env"].get("overrides"))
    reject_nonfinite(cfg)

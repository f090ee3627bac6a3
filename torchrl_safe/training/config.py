"""Validate a recipe configuration before any work starts.

Every check names the setting, the value it got and what is allowed, so that a typo in a
sweep fails in the first second rather than after an hour of training.
"""

from __future__ import annotations

from typing import Any, Iterable

from torchrl_safe.conventions import LIMIT_MODES
from torchrl_safe.envs import available_envs

CRITICS = ("expected", "gaussian", "iqn")
ALGOS = ("sac_lag", "sac")
LOGGERS = ("csv", "tensorboard", "wandb", "none")


class ConfigError(ValueError):
    """A setting has a value that is not allowed."""


def _get(cfg, dotted: str):
    node = cfg
    for part in dotted.split("."):
        try:
            node = node[part]
        except (KeyError, TypeError):
            raise ConfigError(f"Missing setting {dotted!r}.") from None
    return node


def require_choice(cfg, key: str, allowed: Iterable[str]):
    value = _get(cfg, key)
    allowed = tuple(allowed)
    if value not in allowed:
        raise ConfigError(f"{key}={value!r} is not allowed; allowed: {', '.join(allowed)}.")
    return value


def require_number(cfg, key: str, low=None, high=None, low_open=False, integer=False, allow_none=False):
    value = _get(cfg, key)
    if value is None and allow_none:
        return None
    kind = "an integer" if integer else "a number"
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not isinstance(value, int)):
        raise ConfigError(f"{key}={value!r} is not allowed: it must be {kind}.")
    below = value <= low if low_open else value < low if low is not None else False
    above = value > high if high is not None else False
    if below or above:
        left = "(" if low_open else "["
        lo = "-inf" if low is None else low
        hi = "inf" if high is None else high
        raise ConfigError(f"{key}={value!r} is not allowed: it must lie in {left}{lo}, {hi}].")
    return value


def validate_schedule(cfg: Any) -> None:
    """Checks shared by every off-policy recipe (``total_frames``, ``threads`` and ``schedule.*``)."""
    total = require_number(cfg, "total_frames", low=1, integer=True)
    if "threads" in cfg:
        require_number(cfg, "threads", low=1, integer=True)
    fpb = require_number(cfg, "schedule.frames_per_batch", low=1, integer=True)
    require_number(cfg, "schedule.updates_per_batch", low=0, integer=True)
    batch = require_number(cfg, "schedule.batch_size", low=1, integer=True)
    buffer = require_number(cfg, "schedule.buffer_size", low=1, integer=True)
    require_number(cfg, "schedule.init_random_frames", low=0, integer=True)
    after = require_number(cfg, "schedule.update_after", low=0, integer=True)
    require_number(cfg, "schedule.log_every", low=1, integer=True)
    require_number(cfg, "schedule.eval_every", low=0, integer=True)
    require_number(cfg, "schedule.checkpoint_every", low=0, integer=True)
    num_envs = require_number(cfg, "env.num_envs", low=1, integer=True)
    if batch > buffer:
        raise ConfigError(
            f"schedule.batch_size={batch} is not allowed: it must not exceed schedule.buffer_size={buffer}."
        )
    if fpb % num_envs:
        raise ConfigError(
            f"schedule.frames_per_batch={fpb} is not allowed: it must be a multiple of env.num_envs={num_envs}."
        )
    if fpb > total:
        raise ConfigError(
            f"schedule.frames_per_batch={fpb} is not allowed: it must not exceed total_frames={total}."
        )
    if max(after, batch) > total:
        raise ConfigError(
            f"The schedule never updates: updates start after max(schedule.update_after={after}, "
            f"schedule.batch_size={batch}) frames but total_frames={total}. Allowed: total_frames above both."
        )


def validate_wcsac_config(cfg: Any) -> None:
    """Check every setting of ``recipes/wcsac.py`` (raises :class:`ConfigError`)."""
    require_choice(cfg, "env.name", available_envs())
    require_choice(cfg, "critic.name", CRITICS)
    algo = require_choice(cfg, "algo.name", ALGOS)
    require_choice(cfg, "logger.backend", LOGGERS)
    alpha = require_number(cfg, "alpha", low=0.0, high=1.0, low_open=True)
    if algo == "sac" and alpha != 1.0:
        raise ConfigError(f"alpha={alpha} is not allowed with algo=sac (unconstrained): use algo=sac_lag.")
    require_number(cfg, "cost_limit", low=0.0, allow_none=True)
    require_number(cfg, "env.cost_limit", low=0.0)
    if cfg["env"].get("cost_limit_mode", "initial") not in LIMIT_MODES:
        require_choice(cfg, "env.cost_limit_mode", LIMIT_MODES)
    require_number(cfg, "seed", low=0, integer=True)
    require_number(cfg, "eval_episodes", low=1, integer=True)
    require_number(cfg, "algo.lr", low=0.0, low_open=True)
    require_number(cfg, "algo.gamma", low=0.0, high=1.0, low_open=True)
    require_number(cfg, "algo.tau", low=0.0, high=1.0, low_open=True)
    require_number(cfg, "algo.init_entropy_weight", low=0.0, low_open=True)
    require_number(cfg, "algo.init_safety_weight", low=0.0, low_open=True)
    require_number(cfg, "critic.safety_lr_multiplier", low=0.0)
    require_number(cfg, "critic.damping_scale", low=0.0)
    sizes = _get(cfg, "network.hidden_sizes")
    if not sizes or any((not isinstance(h, int)) or h < 1 for h in sizes):
        raise ConfigError(f"network.hidden_sizes={list(sizes)!r} is not allowed: it must be a list of positive integers.")
    validate_schedule(cfg)

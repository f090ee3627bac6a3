"""Validate a recipe configuration before any work starts.

Every check names the setting, the value it got and what is allowed, so that a typo in a
sweep fails in the first second rather than after an hour of training.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping

from torchrl_safe.conventions import LIMIT_MODES
from torchrl_safe.envs import available_envs

CRITICS = ("expected", "gaussian", "iqn")
ACTIVATIONS = ("relu", "tanh", "elu")
# Episode cost limits above this overflow float32 arithmetic in the Lagrangian terms long before
# they are inf themselves (d = 1e39 is inf once d-bar is float32); no cost model here comes close.
MAX_COST_LIMIT = 1e9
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
        raise ConfigError(f"{key}={value!r} is not allowed: it must be {kind}" + (" or null." if allow_none else "."))
    left = "(" if low_open else "["
    lo = "-inf" if low is None else _fmt(low)
    hi = "inf" if high is None else _fmt(high)
    if not math.isfinite(value):  # NaN compares False with every bound: refuse it (and inf) by name
        raise ConfigError(f"{key}={value!r} is not allowed: it must be a finite number in {left}{lo}, {hi}].")
    below = value <= low if low_open else value < low if low is not None else False
    above = value > high if high is not None else False
    if below or above:
        raise ConfigError(f"{key}={value!r} is not allowed: it must lie in {left}{lo}, {hi}].")
    return value


def _fmt(x) -> str:
    return f"{x:g}" if isinstance(x, float) and abs(x) >= 1e6 else str(x)


def require_bool(cfg, key: str, allow_none=False):
    value = _get(cfg, key)
    if value is None and allow_none:
        return None
    if not isinstance(value, bool):
        raise ConfigError(f"{key}={value!r} is not allowed: it must be true or false" +
                          (" or null." if allow_none else "."))
    return value


def require_int_list(cfg, key: str, low=1, allow_none=False, allow_empty=False):
    value = _get(cfg, key)
    if value is None and allow_none:
        return None
    items = list(value) if isinstance(value, (list, tuple)) or _is_list_config(value) else None
    if items is None or (not items and not allow_empty) or any(
            isinstance(h, bool) or not isinstance(h, int) or h < low for h in items):
        shown = items if items is not None else value
        kind = "positive integers" if low == 1 else f"integers >= {low}"
        raise ConfigError(f"{key}={shown!r} is not allowed: it must be a list of {kind}"
                          + (" (may be empty)" if allow_empty else "") + (" or null." if allow_none else "."))
    return items


def _is_list_config(value) -> bool:
    from omegaconf import ListConfig

    return isinstance(value, ListConfig)


def reject_nonfinite(cfg, prefix: str = "") -> None:
    """Refuse NaN and inf anywhere in ``cfg`` (a setting that is not checked by name is still caught)."""
    from omegaconf import OmegaConf

    node = OmegaConf.to_container(cfg, resolve=True) if OmegaConf.is_config(cfg) else cfg
    items = node.items() if isinstance(node, Mapping) else enumerate(node) if isinstance(node, (list, tuple)) else ()
    for k, v in items:
        if prefix == "" and k == "hydra":
            continue
        key = f"{prefix}{k}" if isinstance(k, str) else f"{prefix[:-1]}[{k}]"
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{key}={v!r} is not allowed: every number must be finite.")
        if isinstance(v, (Mapping, list, tuple)):
            reject_nonfinite(v, key + ".")


def require_cost_limit(cfg, key: str, allow_none=False):
    """An episode cost limit: a finite number in [0, MAX_COST_LIMIT] (so that d-bar is finite in float32)."""
    return require_number(cfg, key, low=0.0, high=MAX_COST_LIMIT, allow_none=allow_none)


def require_frames_multiple(cfg, key: str, frames_per_batch: int, what: str = "") -> None:
    """``key`` must be a multiple of the batch: the collector only runs whole batches."""
    value = _get(cfg, key)
    if value % frames_per_batch:
        up = (value // frames_per_batch + 1) * frames_per_batch
        raise ConfigError(
            f"{key}={value}{what} is not allowed: it must be a multiple of schedule.frames_per_batch="
            f"{frames_per_batch} (the collector runs whole batches, so it would run {up} frames); "
            f"allowed: e.g. {up - frames_per_batch} or {up}."
        )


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
    require_frames_multiple(cfg, "total_frames", fpb)
    require_number(cfg, "schedule.eval_episodes_during_training", low=1, integer=True)
    if max(after, batch) > total:
        raise ConfigError(
            f"The schedule never updates: updates start after max(schedule.update_after={after}, "
            f"schedule.batch_size={batch}) frames but total_frames={total}. Allowed: total_frames above both."
        )


def require_device(cfg, key: str = "device", accelerator: bool = False) -> None:
    """``device``: ``cpu``; with ``accelerator`` (the vectorized update of ``seeds=[...]``, which moves its batches
    there) also ``cuda`` / ``cuda:<i>`` when this machine has that GPU. Elsewhere the setting is not passed to the
    networks or envs, so anything but ``cpu`` would be ignored."""
    if key not in cfg or _get(cfg, key) == "cpu":
        return
    value = _get(cfg, key)
    if not accelerator:
        raise ConfigError(f"{key}={value!r} is not allowed: this run is on the CPU only (a GPU is used only by the "
                          "batched update of recipes/wcsac.py seeds=[...]); allowed: cpu.")
    text = str(value)
    if not (text == "cuda" or (text.startswith("cuda:") and text[5:].isdigit())):
        raise ConfigError(f"{key}={value!r} is not allowed: allowed: cpu, cuda, cuda:<index>.")
    import torch

    index = int(text[5:]) if ":" in text else 0
    if not torch.cuda.is_available() or index >= torch.cuda.device_count():
        raise ConfigError(f"{key}={value!r} is not allowed: this machine has {torch.cuda.device_count()} CUDA "
                          f"device(s) (torch {torch.__version__}); use device=cpu.")


def validate_sac_algo(cfg: Any) -> None:
    """The SAC / SAC-Lag settings under ``algo`` (shared by wcsac, sagui and cem's SAC-Lag variants)."""
    require_number(cfg, "algo.lr", low=0.0, low_open=True)
    require_number(cfg, "algo.gamma", low=0.0, high=1.0, low_open=True)
    require_number(cfg, "algo.tau", low=0.0, high=1.0, low_open=True)
    require_number(cfg, "algo.num_qvalue_nets", low=1, integer=True)
    require_number(cfg, "algo.init_entropy_weight", low=0.0, low_open=True)
    require_bool(cfg, "algo.fixed_entropy_weight")
    require_number(cfg, "algo.init_safety_weight", low=0.0, low_open=True)
    algo = _get(cfg, "algo")
    if algo.get("fixed_safety_weight") is not None:
        require_bool(cfg, "algo.fixed_safety_weight")
    if algo.get("safety_actions") is not None:
        from torchrl_safe.objectives.wcsac import SAFETY_ACTIONS

        require_choice(cfg, "algo.safety_actions", SAFETY_ACTIONS)
    target = algo.get("target_entropy", "auto")
    if target != "auto":
        require_number(cfg, "algo.target_entropy")


def validate_network(cfg: Any) -> None:
    require_int_list(cfg, "network.hidden_sizes")
    if _get(cfg, "network").get("activation") is not None:
        require_choice(cfg, "network.activation", ACTIVATIONS)


def validate_critic(cfg: Any) -> None:
    """The ``critic`` node: its name, the Lagrangian settings and each critic's own settings."""
    name = require_choice(cfg, "critic.name", CRITICS)
    require_number(cfg, "critic.safety_lr_multiplier", low=0.0)
    require_number(cfg, "critic.damping_scale", low=0.0)
    critic = _get(cfg, "critic")
    if critic.get("init_safety_weight") is not None:
        require_number(cfg, "critic.init_safety_weight", low=0.0, low_open=True)
    if critic.get("fixed_safety_weight") is not None:
        require_bool(cfg, "critic.fixed_safety_weight")
    if name == "gaussian":
        require_bool(cfg, "critic.mask_variance_target")
        low = require_number(cfg, "critic.var_min", low=0.0, low_open=True)
        high = require_number(cfg, "critic.var_max", low=0.0, low_open=True)
        if low >= high:
            raise ConfigError(f"critic.var_min={low} is not allowed: it must be below critic.var_max={high}.")
    if name == "iqn":
        for key in ("num_quantiles", "num_target_quantiles", "num_cvar_quantiles", "embedding_dim"):
            require_number(cfg, f"critic.{key}", low=1, integer=True)
        require_number(cfg, "critic.kappa", low=0.0, low_open=True)
        require_choice(cfg, "critic.fractions", ("uniform", "random_width"))
        require_int_list(cfg, "critic.head_hidden_sizes", allow_empty=True)
        require_choice(cfg, "critic.embedding_activation", ("relu", "sigmoid"))
        require_number(cfg, "critic.quantile_floor", low=0.0, allow_none=True)
        require_bool(cfg, "critic.share_fractions")


def validate_wcsac_config(cfg: Any, finish: bool = True, accelerator: bool = False) -> None:
    """Check every setting of ``recipes/wcsac.py`` (raises :class:`ConfigError`).

    ``finish=False`` leaves out the last, catch-all check (no NaN/inf anywhere), for a recipe
    that checks more settings by name after this (sagui) and then calls :func:`reject_nonfinite`.
    ``accelerator``: ``device`` may name a GPU (a run of a ``seeds=[...]`` group, see :func:`require_device`).
    """
    env_name = require_choice(cfg, "env.name", available_envs())
    validate_critic(cfg)
    algo = require_choice(cfg, "algo.name", ALGOS)
    require_choice(cfg, "logger.backend", LOGGERS)
    alpha = require_number(cfg, "alpha", low=0.0, high=1.0, low_open=True)
    if algo == "sac" and alpha != 1.0:
        raise ConfigError(f"alpha={alpha} is not allowed with algo=sac (unconstrained): use algo=sac_lag.")
    require_cost_limit(cfg, "cost_limit", allow_none=True)
    require_cost_limit(cfg, "env.cost_limit")
    if cfg["env"].get("cost_limit_mode", "initial") not in LIMIT_MODES:
        require_choice(cfg, "env.cost_limit_mode", LIMIT_MODES)
    if cfg["env"].get("eval_num_envs") is not None:
        require_number(cfg, "env.eval_num_envs", low=1, integer=True)
    require_number(cfg, "seed", low=0, integer=True)
    require_number(cfg, "eval_episodes", low=1, integer=True)
    require_bool(cfg, "resume")
    require_device(cfg, accelerator=accelerator)
    validate_sac_algo(cfg)
    validate_network(cfg)
    validate_schedule(cfg)
    from torchrl_safe.training.schema import validate_env_overrides

    validate_env_overrides(env_name, _get(cfg, "env").get("overrides"))
    if finish:
        reject_nonfinite(cfg)  # the settings not checked by name above

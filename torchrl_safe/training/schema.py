"""Which settings exist: unknown keys and env overrides are refused before any work starts.

Hydra lets ``+key=value`` add any key (its own error message for a typo suggests exactly
that), so ``+alpah=0.5`` or ``+algo.kk=3`` would be accepted and ignored. The schema of a
recipe is the config Hydra composes from the same config groups (``env=``, ``critic=``, ...)
without any value override: every key of the run's config must exist there (whatever the
``+``), apart from the few optional keys the code reads with a default
(:data:`OPTIONAL_KEYS`) and ``env.overrides``, which is checked against the env's own
settings (:func:`validate_env_overrides`). The yaml files stay the single source of the
settings; a hand-kept dataclass schema per group option would duplicate every one of them.

``env.overrides`` is the one open mapping: the ``env_overrides_open`` config node (registered
in :mod:`torchrl_safe.training.hydra_support`, first in each training recipe's defaults)
lifts Hydra's struct mode there, so ``env.overrides.lidar_bins=8`` and
``env.overrides={lidar_bins:8}`` work without a ``+``.
"""

from __future__ import annotations

import difflib
import inspect
import math
from pathlib import Path
from typing import Any, Mapping

from omegaconf import DictConfig, OmegaConf

from torchrl_safe.training.config import ConfigError

CONF_DIR = Path(__file__).resolve().parents[2] / "conf"

# Keys the code reads with a default (``cfg.get(key, default)``) that no yaml file sets; they may be added.
OPTIONAL_KEYS = {
    "env.cost_limit_mode",
    "env.eval_num_envs",
    "env.overrides",
    "network.activation",
    "algo.target_entropy",
    "algo.fixed_safety_weight",
    "algo.safety_actions",
    "critic.init_safety_weight",
    "critic.fixed_safety_weight",
    "sampling.ratio_in_square",
    "sampling.require_both",
}


# -- the composed schema ---------------------------------------------------------------------
def _choices(cfg) -> dict | None:
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        return dict(HydraConfig.get().runtime.choices)
    if isinstance(cfg, DictConfig) and "hydra" in cfg:
        return dict(OmegaConf.to_container(cfg.hydra.runtime.choices))
    return None


def _compose(config_name: str, overrides: list[str], with_hydra: bool = False) -> DictConfig:
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from torchrl_safe.training import hydra_support  # noqa: F401  (registers env_overrides_open)

    if GlobalHydra.instance().is_initialized():
        return compose(config_name, overrides=overrides, return_hydra_config=with_hydra)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(config_name, overrides=overrides, return_hydra_config=with_hydra)


_GROUPS: dict = {}
_REFERENCES: dict = {}


def reference_config(config_name: str, choices: Mapping[str, Any]) -> tuple[DictConfig, set]:
    """The config of ``config_name`` with the run's group choices and no value override, and its groups.

    Cached per process (the conf files do not change while it runs); the result is read, never changed.
    """
    if config_name not in _GROUPS:
        default = _compose(config_name, [], with_hydra=True)
        _GROUPS[config_name] = {g for g in default.hydra.runtime.choices if not g.startswith("hydra")}
    groups = _GROUPS[config_name]
    extra = sorted(g for g in choices if not g.startswith("hydra") and g not in groups)
    if extra:
        g = extra[0]
        raise ConfigError(f"+{g}={choices[g]} is not allowed: {config_name} has no {g!r} config group; "
                          f"its groups: {', '.join(sorted(groups))}.")
    overrides = [f"{g}={choices[g]}" for g in sorted(groups) if choices.get(g) is not None]
    key = (config_name, tuple(overrides))
    if key not in _REFERENCES:
        _REFERENCES[key] = _compose(config_name, overrides)
    return _REFERENCES[key], groups


def _walk(node, prefix=""):
    if isinstance(node, Mapping):
        for k, v in node.items():
            key = f"{prefix}{k}"
            yield key, v
            if key != "env.overrides":
                yield from _walk(v, key + ".")


def _has(tree, dotted: str) -> bool:
    node = tree
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return False
        node = node[part]
    return True


def unknown_keys(cfg, reference) -> list[str]:
    """Dotted keys of ``cfg`` that ``reference`` does not define (their parents first)."""
    plain = OmegaConf.to_container(cfg, resolve=False) if OmegaConf.is_config(cfg) else dict(cfg)
    plain.pop("hydra", None)
    ref = OmegaConf.to_container(reference, resolve=False) if OmegaConf.is_config(reference) else reference
    unknown: list[str] = []
    for key, _ in _walk(plain):
        if any(key.startswith(u + ".") for u in unknown):
            continue
        if not _has(ref, key) and key not in OPTIONAL_KEYS:
            unknown.append(key)
    return unknown


def _suggest(key: str, ref) -> str:
    parent, _, leaf = key.rpartition(".")
    node = ref
    for part in parent.split(".") if parent else []:
        node = node.get(part, {}) if isinstance(node, Mapping) else {}
    names = [str(k) for k in node] if isinstance(node, Mapping) else []
    close = difflib.get_close_matches(leaf, names, n=1)
    where = f"{parent}." if parent else ""
    hint = f" (did you mean {where}{close[0]}?)" if close else ""
    return hint + (f"; allowed under {parent or 'the top level'}: {', '.join(sorted(names))}" if names else "")


def validate_known_keys(cfg, config_name: str, choices: Mapping[str, Any] | None = None) -> None:
    """Refuse every key that ``config_name``'s composed defaults do not define (raises :class:`ConfigError`).

    ``choices``: the run's config-group choices; by default read from the running Hydra app or from
    ``cfg.hydra`` (``compose(..., return_hydra_config=True)``).
    """
    choices = choices if choices is not None else _choices(cfg)
    if choices is None:
        raise ConfigError("validate_known_keys needs the config-group choices: compose with return_hydra_config=True.")
    reference, _ = reference_config(config_name, choices)
    unknown = unknown_keys(cfg, reference)
    if unknown:
        key = unknown[0]
        value = OmegaConf.select(cfg, key) if OmegaConf.is_config(cfg) else None
        if OmegaConf.is_config(value):
            value = OmegaConf.to_container(value)
        ref = OmegaConf.to_container(reference)
        raise ConfigError(f"{key}={value!r} is not allowed: {key!r} is not a setting of {config_name} "
                          f"(with or without +){_suggest(key, ref)}.")


# -- env overrides ------------------------------------------------------------------------------
_NOT_SETTINGS = {"self", "batch_size", "seed", "device", "config"}


def env_settings(name: str) -> dict[str, Any] | None:
    """The settings ``env.overrides`` may set for env ``name``, with their defaults (None: unknown family)."""
    from torchrl_safe.envs import basicnav, classic_control, spy
    from torchrl_safe.envs.navigation import suite

    if name in suite.TASKS:
        import dataclasses

        base = suite.TASKS[name][0]
        return {**{f.name: getattr(base, f.name) for f in dataclasses.fields(base)}, "obs_parts": True,
                "physics_threads": 1}
    classes = {"spy_unimodal": spy.SpyEnv, "spy_bimodal": spy.SpyEnv, "basicnav": basicnav.BasicNavEnv,
               "mountaincar": classic_control.ConstrainedMountainCarEnv,
               "cartpole": classic_control.ConstrainedCartPoleEnv}
    cls = classes.get(name)
    if cls is None:
        return None
    fixed = {"bimodal"} if cls is spy.SpyEnv else set()
    params = inspect.signature(cls.__init__).parameters
    return {k: p.default for k, p in params.items()
            if k not in _NOT_SETTINGS | fixed and p.kind is p.POSITIONAL_OR_KEYWORD}


def _type_error(key: str, value, default) -> str | None:
    if isinstance(value, float) and not math.isfinite(value):
        return "it must be a finite number"
    if default is None:
        return None
    if isinstance(default, bool):
        return None if isinstance(value, bool) else "it must be true or false"
    if isinstance(default, int):
        return None if isinstance(value, int) and not isinstance(value, bool) else "it must be an integer"
    if isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        return None if ok else "it must be a number"
    if isinstance(default, str):
        return None if isinstance(value, str) else "it must be a string"
    if isinstance(default, (tuple, list)):
        if not isinstance(value, (tuple, list)):
            return "it must be a list"
        flat = [v for x in value for v in (x if isinstance(x, (list, tuple)) else [x])]
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in flat):
            return "it must be a list of finite numbers"
    return None


def validate_env_overrides(name: str, overrides, probe: bool = True) -> None:
    """Check ``env.overrides`` against env ``name``'s own settings (raises :class:`ConfigError`).

    Names and types are checked against the env's settings; then (``probe``) a one-world env is
    built so that the env's own range checks run now, with their message under ``env.overrides``.
    """
    overrides = OmegaConf.to_container(overrides, resolve=True) if OmegaConf.is_config(overrides) else overrides
    overrides = overrides or {}
    if not isinstance(overrides, Mapping):
        raise ConfigError(f"env.overrides={overrides!r} is not allowed: it must be a mapping of env settings, "
                          f"e.g. env.overrides.max_episode_steps=200.")
    settings = env_settings(name)
    for key, value in overrides.items():
        if settings is not None and key not in settings:
            close = difflib.get_close_matches(str(key), list(settings), n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise ConfigError(f"env.overrides.{key}={value!r} is not allowed: {key!r} is not a setting of "
                              f"env={name}{hint}; allowed: {', '.join(sorted(settings))}.")
        if key == "cost_limit" and value is not None:
            from torchrl_safe.training.config import require_cost_limit

            require_cost_limit({"env": {"overrides": {key: value}}}, "env.overrides.cost_limit")
        problem = _type_error(key, value, settings.get(key) if settings else None)
        if problem:
            default = settings.get(key) if settings else None
            raise ConfigError(f"env.overrides.{key}={value!r} is not allowed for env={name}: {problem}"
                              + (f" (default {default!r})." if default is not None else "."))
    if probe and overrides:
        from torchrl_safe.envs import make_env

        try:
            make_env(name, batch_size=1, seed=0, **overrides)
        except (ValueError, TypeError) as err:
            raise ConfigError(f"env.overrides={overrides!r} is not allowed for env={name}: {err}") from None

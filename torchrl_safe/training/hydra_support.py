"""Hydra glue shared by the recipes: resolvers used in ``conf/`` and the ``env_overrides_open`` config node."""

from __future__ import annotations

import hashlib

from omegaconf import OmegaConf


MAX_NAME = 100


def run_name(overrides: str) -> str:
    """A directory name for a run: its overrides, ``default`` if none, hashed if too long.

    A path separator in a value (``guide=/runs/g``) is written as ``_`` and the name then always carries
    the hash of the original, so the name stays one directory level and distinct. Deterministic, so rerunning
    the same command (with ``resume=true``) finds the same directory.
    """
    if not overrides:
        return "default"
    digest = hashlib.sha1(overrides.encode()).hexdigest()[:10]
    flat = overrides.replace("/", "_")
    if flat != overrides:
        return f"{flat[:MAX_NAME - 12]}__{digest}"
    if len(overrides) <= MAX_NAME:
        return overrides
    return f"{overrides[:MAX_NAME - 12]}__{digest}"


def register_resolvers() -> None:
    """Register ``${run_name:${hydra.job.override_dirname}}`` (see :func:`run_name`)."""
    if not OmegaConf.has_resolver("run_name"):
        OmegaConf.register_new_resolver("run_name", run_name)


def register_configs() -> None:
    """Register ``env_overrides_open``: an ``env.overrides`` mapping outside Hydra's struct mode.

    First in the training recipes' defaults, it lets ``env.overrides.<setting>=value`` (and
    ``env.overrides={...}``) add env settings without a ``+``; the env yaml merges its
    ``overrides: {}`` into it and the flag stays. The settings are then checked against the env's
    own (:func:`torchrl_safe.training.schema.validate_env_overrides`).
    """
    from hydra.core.config_store import ConfigStore

    node = OmegaConf.create({"env": {"overrides": {}}})
    OmegaConf.set_struct(node.env.overrides, False)
    ConfigStore.instance().store(name="env_overrides_open", node=node)


register_resolvers()
register_configs()

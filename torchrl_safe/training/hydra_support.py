"""Hydra glue shared by the recipes: resolvers used in ``conf/``."""

from __future__ import annotations

import hashlib

from omegaconf import OmegaConf


MAX_NAME = 100


def run_name(overrides: str) -> str:
    """A directory name for a run: its overrides, ``default`` if none, hashed if too long.

    Deterministic, so rerunning the same command (with ``resume=true``) finds the same
    directory.
    """
    if not overrides:
        return "default"
    if len(overrides) <= MAX_NAME:
        return overrides
    digest = hashlib.sha1(overrides.encode()).hexdigest()[:10]
    return f"{overrides[:MAX_NAME - 12]}__{digest}"


def register_resolvers() -> None:
    """Register ``${run_name:${hydra.job.override_dirname}}`` (see :func:`run_name`)."""
    if not OmegaConf.has_resolver("run_name"):
        OmegaConf.register_new_resolver("run_name", run_name)


register_resolvers()

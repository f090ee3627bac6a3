"""Hydra glue shared by the recipes: resolvers used in ``conf/``."""

from __future__ import annotations

from omegaconf import OmegaConf


def register_resolvers() -> None:
    """``${run_name:${hydra.job.override_dirname}}`` -> the overrides, or ``default`` if none."""
    if not OmegaConf.has_resolver("run_name"):
        OmegaConf.register_new_resolver("run_name", lambda overrides: overrides or "default")


register_resolvers()

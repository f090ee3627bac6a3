"""A registry of named CMDPs: ``make_env(name, ...)`` and ``available_envs()``.

Each env module registers its factories with :func:`register_env`. A factory takes
``batch_size``, ``seed``, ``device`` and keyword overrides and returns a TorchRL env whose
base env exposes ``cost_limit`` (the episode cost limit ``d``) and ``max_episode_steps``
(the horizon ``T``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from torchrl.envs import EnvBase


@dataclass(frozen=True)
class EnvEntry:
    name: str
    factory: Callable[..., EnvBase]
    description: str = ""
    defaults: dict = field(default_factory=dict)


_REGISTRY: dict[str, EnvEntry] = {}


def register_env(name: str, description: str = "", **defaults):
    """Decorator: register ``factory(batch_size, seed, device, **overrides)`` as ``name``.

    ``defaults`` are keyword arguments passed to the factory unless overridden.
    """

    def decorator(factory):
        if name in _REGISTRY:
            raise ValueError(f"An env named {name!r} is already registered.")
        _REGISTRY[name] = EnvEntry(name, factory, description, dict(defaults))
        return factory

    return decorator


def available_envs() -> list[str]:
    """The names :func:`make_env` accepts, sorted."""
    return sorted(_REGISTRY)


def env_entry(name: str) -> EnvEntry:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(
            f"env={name!r} is not a known environment; allowed: {', '.join(available_envs())}."
        ) from None


def make_env(
    name: str,
    batch_size: int | tuple[int, ...] = 1,
    seed: int | None = None,
    device="cpu",
    **overrides,
) -> EnvBase:
    """Build the registered env ``name`` with ``batch_size`` worlds.

    Args:
        name: one of :func:`available_envs`.
        batch_size: number of worlds simulated together (an int or a 1-tuple).
        seed: seeds every random draw of the env (layouts, noise, dynamics).
        device: the device of the env's tensors.
        **overrides: env-specific settings (see each env's docstring).
    """
    entry = env_entry(name)
    if isinstance(batch_size, int):
        batch_size = (batch_size,)
    batch_size = tuple(batch_size)
    if len(batch_size) != 1 or batch_size[0] < 1:
        raise ValueError(
            f"batch_size={batch_size} is not allowed: torchrl-safe envs take one batch "
            "dimension with at least one world, e.g. batch_size=8."
        )
    kwargs = {**entry.defaults, **overrides}
    env = entry.factory(batch_size=batch_size, seed=seed, device=device, **kwargs)
    return env

"""Save and restore the full state of a (transformed) env, so a resumed run continues exactly.

A native env supports this by defining ``get_state() -> dict`` and ``set_state(dict)`` on its
base env; the dict holds tensors and plain Python values only (ints, floats, strings, lists,
dicts), so a checkpoint holding it loads with ``torch.load(..., weights_only=True)``.

:class:`TensorEnvState` is the mixin of the torch-tensor envs (Spy, BasicNav, classic
control): it saves the named per-world tensors and the ``torch.Generator``.
:class:`~torchrl_safe.envs.navigation.env.NavigationEnv` saves the MuJoCo integration state of
every world, its numpy per-world arrays and its numpy ``Generator``.

Envs without the two methods (e.g. a gymnasium-wrapped third-party env) cannot be restored:
:func:`env_state` returns ``None`` and callers fall back to a freshly seeded env.
"""

from __future__ import annotations

import numpy as np
import torch

ENV_STATE_FORMAT = "torchrl_safe.env_state/1"


def base_env(env):
    """The innermost env of a ``TransformedEnv`` chain."""
    while hasattr(env, "base_env"):
        env = env.base_env
    return env


def supports_state(env) -> bool:
    base = base_env(env)
    return callable(getattr(base, "get_state", None)) and callable(getattr(base, "set_state", None))


def env_state(env) -> dict | None:
    """The state of ``env`` (base env and transforms), or None if its base env cannot be saved."""
    if not supports_state(env):
        return None
    state = {"format": ENV_STATE_FORMAT, "base": base_env(env).get_state()}
    transform = getattr(env, "transform", None)
    if transform is not None:
        state["transform"] = {k: v.detach().clone() for k, v in transform.state_dict().items()}
    return state


def set_env_state(env, state: dict) -> None:
    """Restore what :func:`env_state` returned (to an env built with the same settings)."""
    if not isinstance(state, dict) or state.get("format") != ENV_STATE_FORMAT:
        raise ValueError(f"not an env state (expected format {ENV_STATE_FORMAT!r}).")
    base_env(env).set_state(state["base"])
    transform = getattr(env, "transform", None)
    if transform is not None and state.get("transform"):
        transform.load_state_dict(state["transform"], strict=False)


class EnvCheckpoint:
    """``state_dict``/``load_state_dict`` over an env, for a trainer's ``extra_state``.

    An env that cannot be saved gives an empty state; loading an empty state leaves the env
    as built (the caller has already been warned by the trainer's own env check).
    """

    def __init__(self, env):
        self.env = env

    def state_dict(self) -> dict:
        return env_state(self.env) or {}

    def load_state_dict(self, state: dict) -> None:
        if state:
            set_env_state(self.env, state)


# -- helpers for envs ------------------------------------------------------------------------
def numpy_to_state(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.array(x, copy=True))


def numpy_from_state(t: torch.Tensor, like: np.ndarray | None = None) -> np.ndarray:
    out = t.detach().cpu().numpy().copy()
    if like is not None:
        out = out.astype(like.dtype, copy=False).reshape(like.shape)
    return out


def generator_state(rng: np.random.Generator) -> dict:
    """A numpy ``Generator``'s bit-generator state (plain ints and strings)."""
    return _plain(rng.bit_generator.state)


def set_generator_state(rng: np.random.Generator, state: dict) -> None:
    name = state.get("bit_generator")
    if name != type(rng.bit_generator).__name__:
        raise ValueError(f"generator state is for {name!r}, the env uses {type(rng.bit_generator).__name__!r}.")
    rng.bit_generator.state = state


def _plain(x):
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return torch.from_numpy(x.copy())
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating):
        return float(x)
    return x


class TensorEnvState:
    """Mixin: ``get_state``/``set_state`` for envs whose state is tensors and a ``torch.Generator``.

    Subclasses list their per-world tensor attributes in ``_state_tensors``; the generator is
    ``self._rng``.
    """

    _state_tensors: tuple[str, ...] = ()

    def get_state(self) -> dict:
        return {
            "class": type(self).__name__,
            "rng": self._rng.get_state(),
            "tensors": {name: getattr(self, name).detach().clone() for name in self._state_tensors},
        }

    def set_state(self, state: dict) -> None:
        if state.get("class") != type(self).__name__:
            raise ValueError(f"env state is for {state.get('class')!r}, not {type(self).__name__!r}.")
        self._rng.set_state(state["rng"])
        for name in self._state_tensors:
            current = getattr(self, name)
            saved = state["tensors"][name]
            if saved.shape != current.shape or saved.dtype != current.dtype:
                raise ValueError(f"env state {name} has shape {tuple(saved.shape)} {saved.dtype}, "
                                 f"the env {tuple(current.shape)} {current.dtype} (another batch size?).")
            setattr(self, name, saved.clone().to(current.device))

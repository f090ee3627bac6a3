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


def block_size(batch_size, seeds) -> int:
    """Worlds per block when the first batch dimension of ``batch_size`` is split into ``len(seeds)`` blocks."""
    seeds = [int(s) for s in seeds]
    n = int(batch_size[0]) if len(batch_size) else 1
    if not seeds or n % len(seeds):
        raise ValueError(f"seed_blocks({seeds}): the env's {n} worlds (batch {tuple(batch_size)}) do not split into "
                         f"{len(seeds)} equal blocks.")
    return n // len(seeds)


def seed_blocks(env, seeds) -> None:
    """Give block ``s`` of ``env``'s worlds (rows ``s*n .. (s+1)*n - 1`` of its first batch dimension) its own
    random stream seeded with ``seeds[s]``: block ``s`` then draws what a ``len(seeds)``-times smaller env
    seeded with ``seeds[s]`` draws (what :class:`~torchrl_safe.training.VectorizedOffPolicyTrainer` needs so
    that every run of a group collects in the env of its own seed)."""
    base = base_env(env)
    if not callable(getattr(base, "seed_blocks", None)):
        raise TypeError(f"{type(base).__name__} has no per-block random streams (seed_blocks).")
    base.seed_blocks(seeds)


class TensorEnvState:
    """Mixin: ``get_state``/``set_state`` for envs whose state is tensors and a ``torch.Generator``.

    Subclasses list their per-world tensor attributes in ``_state_tensors``; the generator is
    ``self._rng``, and draws go through :meth:`_rand` / :meth:`_randn` (shape ``[*batch, ...]``) so
    that :meth:`seed_blocks` can give blocks of worlds their own streams.
    """

    _state_tensors: tuple[str, ...] = ()
    _block_rngs: list | None = None

    def seed_blocks(self, seeds) -> None:
        """Block ``s`` of the first batch dimension draws from its own generator seeded with ``seeds[s]``."""
        block_size(self.batch_size, seeds)
        self._block_rngs = [torch.Generator(device=self.device).manual_seed(int(s)) for s in seeds]

    def _draw(self, fn, shape, rows) -> torch.Tensor:
        if self._block_rngs is None:
            return fn(tuple(shape), generator=self._rng, device=self.device)
        k = len(self._block_rngs)
        n = shape[0] // k
        drawn = [True] * k if rows is None else rows.reshape(k, -1).any(-1).tolist()
        return torch.cat([fn((n, *shape[1:]), generator=g, device=self.device) if d
                          else torch.zeros((n, *shape[1:]), device=self.device)
                          for g, d in zip(self._block_rngs, drawn)])

    def _rand(self, shape, rows: torch.Tensor | None = None) -> torch.Tensor:
        """Uniform [0, 1) draws of ``shape`` (leading dimension: the worlds). ``rows`` (a mask of the worlds
        that use the draw, e.g. those being reset): with :meth:`seed_blocks`, a block none of whose worlds is
        in it draws nothing (and gets zeros), as its own env would not have been called."""
        return self._draw(torch.rand, shape, rows)

    def _randn(self, shape, rows: torch.Tensor | None = None) -> torch.Tensor:
        """Standard normal draws of ``shape``, see :meth:`_rand`."""
        return self._draw(torch.randn, shape, rows)

    def get_state(self) -> dict:
        state = {
            "class": type(self).__name__,
            "rng": self._rng.get_state(),
            "tensors": {name: getattr(self, name).detach().clone() for name in self._state_tensors},
        }
        if self._block_rngs is not None:
            state["block_rngs"] = [g.get_state() for g in self._block_rngs]
        return state

    def set_state(self, state: dict) -> None:
        if state.get("class") != type(self).__name__:
            raise ValueError(f"env state is for {state.get('class')!r}, not {type(self).__name__!r}.")
        blocks = state.get("block_rngs")
        if (blocks is None) != (self._block_rngs is None) or (blocks is not None
                                                               and len(blocks) != len(self._block_rngs)):
            raise ValueError(f"env state has {len(blocks) if blocks else 'no'} per-block streams, the env "
                             f"{len(self._block_rngs) if self._block_rngs else 'none'}.")
        self._rng.set_state(state["rng"])
        for g, saved in zip(self._block_rngs or [], blocks or []):
            g.set_state(saved)
        for name in self._state_tensors:
            current = getattr(self, name)
            saved = state["tensors"][name]
            if saved.shape != current.shape or saved.dtype != current.dtype:
                raise ValueError(f"env state {name} has shape {tuple(saved.shape)} {saved.dtype}, "
                                 f"the env {tuple(current.shape)} {current.dtype} (another batch size?).")
            setattr(self, name, saved.clone().to(current.device))

r"""Input normalisation from an env's observation bounds (chapter 6's policies and critics).

MountainCar's velocity spans :math:`\pm 0.07` while its position spans 1.8: a ReLU network fed
the raw observation barely sees the velocity (issue 13 measured this as the main cause of CEM's
unsafe MountainCar runs). :class:`ObservationBoundsNorm` maps every entry with finite bounds
:math:`[l, h]` affinely onto :math:`[-1, 1]`,

.. math::
    z = \frac{x - (h + l)/2}{(h - l)/2},

and passes entries with an infinite (or degenerate, :math:`h = l`) bound through unchanged
(:math:`z = x`): there is no scale to take from an unbounded spec, and guessing one from data
would make the input depend on the run. CartPole's velocities, or the navigation suite's
velocity sensors, are such entries; an env whose bounds are all infinite gets an identity
transform (:attr:`ObservationBoundsNorm.is_identity`).

It is torchrl's :class:`~torchrl.envs.transforms.ObservationNorm` with ``loc``/``scale`` taken
from the spec, so it works on any env, writes to ``out_keys`` (by default a new entry
``"observation_norm"``, leaving the env-unit ``"observation"`` for the k-NN entropy's
particles) and transforms the spec like ``ObservationNorm`` does.

:func:`fold_into_linear` folds the same affine map into a network's first ``nn.Linear``, so a
policy trained on normalised inputs can be saved as one that reads raw observations (policy
files stay usable without the transform, e.g. as SaGui guides).
"""

from __future__ import annotations

import torch
from torch import nn
from torchrl.envs import EnvBase
from torchrl.envs.transforms import ObservationNorm

NORMALIZED_OBSERVATION_KEY = "observation_norm"


def bounds_loc_scale(low: torch.Tensor, high: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(loc, scale, finite)`` mapping ``[low, high]`` onto ``[-1, 1]``; identity where a bound is not finite."""
    low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
    # an Unbounded spec's space reports +-float32 max, whose width overflows: treated as infinite
    finite = torch.isfinite(low) & torch.isfinite(high) & torch.isfinite(high - low) & (high > low) \
        & (low.abs() < 1e30) & (high.abs() < 1e30)
    loc = torch.where(finite, (high + low) / 2, torch.zeros_like(low))
    scale = torch.where(finite, (high - low) / 2, torch.ones_like(low))
    return loc, scale, finite


class ObservationBoundsNorm(ObservationNorm):
    """``ObservationNorm`` whose ``loc``/``scale`` map the spec's finite bounds onto ``[-1, 1]`` (module docstring).

    Args:
        low, high: the bounds of one observation (``[D]``; batch dims of a spec are dropped by
            :meth:`from_env`).
        in_keys: the entries read (``["observation"]``).
        out_keys: the entries written (``["observation_norm"]``; the same as ``in_keys`` for in place).
    """

    def __init__(self, low, high, in_keys=("observation",), out_keys=(NORMALIZED_OBSERVATION_KEY,)):
        loc, scale, finite = bounds_loc_scale(low, high)
        super().__init__(loc=loc, scale=scale, in_keys=list(in_keys), out_keys=list(out_keys),
                         standard_normal=True)
        self.register_buffer("finite", finite)

    @property
    def is_identity(self) -> bool:
        """True when no entry has finite bounds (the transform changes nothing)."""
        return not bool(self.finite.any())

    @classmethod
    def from_env(cls, env: EnvBase, in_key="observation", out_key=NORMALIZED_OBSERVATION_KEY) -> "ObservationBoundsNorm":
        """Bounds from ``env.observation_spec[in_key]`` (``Bounded``: its low/high; anything else: no bounds)."""
        spec = env.observation_spec[in_key]
        dim = spec.shape[-1]
        space = getattr(spec, "space", None)
        low, high = getattr(space, "low", None), getattr(space, "high", None)
        if low is None or high is None:
            low, high = torch.full((dim,), -float("inf")), torch.full((dim,), float("inf"))
        else:
            low = torch.as_tensor(low).expand(spec.shape).reshape(-1, dim)[0]
            high = torch.as_tensor(high).expand(spec.shape).reshape(-1, dim)[0]
        return cls(low, high, in_keys=[in_key], out_keys=[out_key])

    def loc_scale(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.loc.detach().clone(), self.scale.detach().clone()


def first_linear(module: nn.Module) -> nn.Linear:
    for m in module.modules():
        if isinstance(m, nn.Linear):
            return m
    raise ValueError(f"{type(module).__name__} has no nn.Linear to fold a normalisation into.")


@torch.no_grad()
def fold_into_linear(linear: nn.Linear, loc: torch.Tensor, scale: torch.Tensor) -> nn.Linear:
    r"""Make ``linear(x) == old_linear((x - loc) / scale)``: :math:`W' = W/s`, :math:`b' = b - W (l/s)`."""
    loc, scale = loc.to(linear.weight), scale.to(linear.weight)
    if linear.bias is not None:
        linear.bias.sub_(linear.weight @ (loc / scale))
    linear.weight.div_(scale)
    return linear

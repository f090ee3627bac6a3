"""Spec helpers shared by the native envs."""

from __future__ import annotations

import torch
from torchrl.data import Categorical, Composite


def done_spec(batch_size, device) -> Composite:
    """``done``, ``terminated`` and ``truncated`` flags, ``bool [*B, 1]`` each."""
    B = tuple(batch_size)
    return Composite(
        {k: Categorical(2, shape=(*B, 1), dtype=torch.bool, device=device) for k in ("done", "terminated", "truncated")},
        shape=B,
        device=device,
    )

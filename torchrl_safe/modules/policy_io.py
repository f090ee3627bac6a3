"""Save and load trained policies in one self-describing file.

A policy file (``policy.pt``) holds the actor's weights and everything needed to build it
again without the training config: its kind, input size, the ordered names of the
observation parts it reads, the action bounds and the network shape. SaGui loads guides
from such files, whichever recipe trained them (SAC-Lag, CEM, ...).
"""

from __future__ import annotations

from pathlib import Path

import torch

from torchrl_safe.modules.networks import build_tanh_normal_actor

POLICY_FORMAT = "torchrl_safe.policy/1"
_BUILDERS = {"tanh_normal": build_tanh_normal_actor}


def register_policy_kind(kind: str, builder):
    """Register ``builder(**spec['net'])`` for policy files of ``kind``."""
    _BUILDERS[kind] = builder


def save_policy(path, actor: torch.nn.Module, kind: str, net: dict, observation_keys=None, **metadata):
    """Write ``actor`` to ``path``.

    Args:
        kind: the builder that rebuilds the actor (``"tanh_normal"``, ...).
        net: the builder's keyword arguments (sizes, bounds, activation, keys).
        observation_keys: the ordered observation part names the actor's input is made of
            (a safety mapping selects these from a student's observation).
        **metadata: anything else worth keeping (env name, overrides, frames, ...).
    """
    if kind not in _BUILDERS:
        raise ValueError(f"kind={kind!r} is not a known policy kind; allowed: {sorted(_BUILDERS)}.")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": POLICY_FORMAT,
        "kind": kind,
        "net": {k: (v.tolist() if isinstance(v, torch.Tensor) else v) for k, v in net.items()},
        "observation_keys": list(observation_keys) if observation_keys is not None else None,
        "metadata": metadata,
        "state_dict": actor.state_dict(),
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def load_policy(path):
    """Rebuild a saved actor. Returns ``(actor, spec)``, ``spec`` being the file's description."""
    path = Path(path)
    if path.is_dir():
        path = path / "policy.pt"
    if not path.exists():
        raise FileNotFoundError(f"No policy file at {path} (expected a policy.pt written by save_policy).")
    payload = torch.load(path, map_location="cpu", weights_only=False)
    if payload.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path} is not a torchrl-safe policy file (format={payload.get('format')!r}).")
    actor = _BUILDERS[payload["kind"]](**payload["net"])
    actor.load_state_dict(payload["state_dict"])
    return actor, {k: v for k, v in payload.items() if k != "state_dict"}

"""Save and load trained policies in one self-describing file.

A policy file (``policy.pt``) holds the actor's weights and everything needed to build it
again without the training config: its kind, input size, the ordered names of the
observation parts it reads, the action bounds and the network shape. SaGui loads guides
from such files, whichever recipe trained them (SAC-Lag, CEM, ...).
"""

from __future__ import annotations

from pathlib import Path

import torch

from torchrl_safe.io import FileFormatError, atomic_torch_save, require_mapping, safe_torch_load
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
    return atomic_torch_save(payload, path)


def load_policy(path):
    """Rebuild a saved actor. Returns ``(actor, spec)``, ``spec`` being the file's description.

    The file is read with ``weights_only=True`` (a crafted pickle never runs) and checked
    before anything is built: a file that is not a policy file raises :class:`FileFormatError`
    naming it and what was expected.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "policy.pt"
    expected = f"a torchrl-safe policy file (format {POLICY_FORMAT!r}, written by save_policy)"
    if not path.exists():
        raise FileNotFoundError(f"No policy file at {path} (expected {expected}).")
    payload = safe_torch_load(path, expected)
    require_mapping(payload, path, expected, ("format",))
    if payload.get("format") != POLICY_FORMAT:
        raise FileFormatError(f"{path} is not {expected}: its format is {payload.get('format')!r}.")
    require_mapping(payload, path, expected, ("kind", "net", "state_dict", "observation_keys", "metadata"))
    if payload["kind"] not in _BUILDERS:
        raise FileFormatError(f"{path} holds a policy of kind {payload['kind']!r}; known kinds: {sorted(_BUILDERS)}.")
    if not isinstance(payload["net"], dict) or not isinstance(payload["state_dict"], dict):
        raise FileFormatError(f"{path} is not {expected}: its 'net' or 'state_dict' is not a dict.")
    try:
        actor = _BUILDERS[payload["kind"]](**payload["net"])
        actor.load_state_dict(payload["state_dict"])
    except (TypeError, ValueError, RuntimeError, KeyError) as err:
        first = str(err).strip().splitlines()[0][:300] if str(err).strip() else type(err).__name__
        raise FileFormatError(f"{path}: its weights do not fit the {payload['kind']} network it describes "
                              f"({first}).") from None
    return actor, {k: v for k, v in payload.items() if k != "state_dict"}

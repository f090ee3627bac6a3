r"""Save and load trained policies in one self-describing file.

A policy file (``policy.pt``) holds the actor's weights and everything needed to build it
again without the training config: its kind, input size, the ordered names of the
observation parts it reads, the action bounds and the network shape. SaGui loads guides
from such files, whichever recipe trained them (SAC-Lag, CEM, ...).

A file may also carry critics beside the actor (``critics={"cost": ...}``): a SaGui guide
keeps its cost critic :math:`Q^c_\diamond(s, a)` and the per-step limit :math:`\bar d` it was
held to, which the student's look-ahead switch reads (:func:`load_critic`). Everything is
stored as plain state dicts, numbers, strings and lists, and read with ``weights_only=True``.
"""

from __future__ import annotations

from pathlib import Path

import torch

from torchrl_safe.io import FileFormatError, atomic_torch_save, require_mapping, safe_torch_load
from torchrl_safe.modules.networks import build_state_action_critic, build_tanh_normal_actor

POLICY_FORMAT = "torchrl_safe.policy/1"
_BUILDERS = {"tanh_normal": build_tanh_normal_actor}
_CRITIC_BUILDERS = {"state_action": build_state_action_critic}


def _plain(net: dict) -> dict:
    return {k: (v.tolist() if isinstance(v, torch.Tensor) else list(v) if isinstance(v, tuple) else v)
            for k, v in net.items()}


def register_policy_kind(kind: str, builder):
    """Register ``builder(**spec['net'])`` for policy files of ``kind``."""
    _BUILDERS[kind] = builder


def save_policy(path, actor: torch.nn.Module, kind: str, net: dict, observation_keys=None, critics=None, **metadata):
    """Write ``actor`` to ``path``.

    Args:
        kind: the builder that rebuilds the actor (``"tanh_normal"``, ...).
        net: the builder's keyword arguments (sizes, bounds, activation, keys).
        observation_keys: the ordered observation part names the actor's input is made of
            (a safety mapping selects these from a student's observation).
        critics: optional ``{name: {"kind": "state_action", "net": {...}, "state_dict": {...},
            "info": {...}}}``: critics saved beside the actor (``net``: the keyword arguments of
            :func:`~torchrl_safe.modules.build_state_action_critic`; ``info``: plain values such
            as the per-step limit ``d_bar`` the cost critic was held to).
        **metadata: anything else worth keeping (env name, overrides, frames, ...).
    """
    if kind not in _BUILDERS:
        raise ValueError(f"kind={kind!r} is not a known policy kind; allowed: {sorted(_BUILDERS)}.")
    saved_critics = {}
    for name, critic in (critics or {}).items():
        if critic.get("kind") not in _CRITIC_BUILDERS:
            raise ValueError(f"critics[{name!r}] has kind={critic.get('kind')!r}; allowed: {sorted(_CRITIC_BUILDERS)}.")
        saved_critics[name] = {"kind": critic["kind"], "net": _plain(critic["net"]),
                               "state_dict": {k: v.detach().clone() for k, v in critic["state_dict"].items()},
                               "info": dict(critic.get("info") or {})}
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
    if saved_critics:
        payload["critics"] = saved_critics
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
    actor = _rebuild(_BUILDERS[payload["kind"]], payload["net"], payload["state_dict"], path,
                     f"its weights do not fit the {payload['kind']} network it describes")
    critics = payload.get("critics") or {}
    if not isinstance(critics, dict):
        raise FileFormatError(f"{path} is not {expected}: its 'critics' is not a dict.")
    spec = {k: v for k, v in payload.items() if k not in ("state_dict", "critics")}
    spec["critics"] = {name: {k: v for k, v in c.items() if k != "state_dict"} for name, c in critics.items()
                       if isinstance(c, dict)}
    return actor, spec


def _rebuild(builder, net: dict, state_dict: dict, path, problem: str) -> torch.nn.Module:
    """``builder(**net)`` with ``state_dict`` loaded; a mismatch raises :class:`FileFormatError` saying ``problem``."""
    try:
        module = builder(**net)
        module.load_state_dict(state_dict)
    except (TypeError, ValueError, RuntimeError, KeyError) as err:
        first = str(err).strip().splitlines()[0][:300] if str(err).strip() else type(err).__name__
        raise FileFormatError(f"{path}: {problem} ({first}).") from None
    return module


def load_critic(path, name: str = "cost"):
    """Rebuild the critic ``name`` a policy file carries. Returns ``(critic, info)``, or ``None`` when the
    file has no such critic (a policy saved without it, e.g. by CEM or an older guide).

    Read weights-only like :func:`load_policy`; a critic entry that is not what it should be raises
    :class:`FileFormatError` naming the file.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "policy.pt"
    expected = f"a torchrl-safe policy file (format {POLICY_FORMAT!r}, written by save_policy)"
    payload = safe_torch_load(path, expected)
    require_mapping(payload, path, expected, ("format",))
    if payload.get("format") != POLICY_FORMAT:
        raise FileFormatError(f"{path} is not {expected}: its format is {payload.get('format')!r}.")
    critics = payload.get("critics") or {}
    if not isinstance(critics, dict):
        raise FileFormatError(f"{path} is not {expected}: its 'critics' is not a dict.")
    if name not in critics:
        return None
    entry = critics[name]
    if not isinstance(entry, dict) or entry.get("kind") not in _CRITIC_BUILDERS \
            or not isinstance(entry.get("net"), dict) or not isinstance(entry.get("state_dict"), dict):
        raise FileFormatError(f"{path}: its critic {name!r} is not a critic entry (kind one of "
                              f"{sorted(_CRITIC_BUILDERS)}, a 'net' dict and a 'state_dict').")
    critic = _rebuild(_CRITIC_BUILDERS[entry["kind"]], entry["net"], entry["state_dict"], path,
                      f"the weights of its critic {name!r} do not fit the network it describes")
    critic.requires_grad_(False)
    return critic, dict(entry.get("info") or {})

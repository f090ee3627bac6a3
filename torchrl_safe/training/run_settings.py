"""A resumed run must be the run it continues: its settings are compared before any work.

At a fresh start, :func:`check_run_settings` writes ``settings.json`` in the run directory
(atomically): every setting of the run, flattened to dotted keys, and the text of Hydra's
``.hydra/*.yaml`` files. A launch with ``resume=true``

* is refused if the run has no checkpoint (for SaGui: neither ``guide/`` nor ``student/``);
* is refused if a checkpoint is still the file that was there at the fresh start (recorded in
  ``settings.json``): it belongs to the run the fresh start replaced, not to this one (a fresh
  start killed before its first checkpoint);
* is refused if a setting outside the recipe's allow-list (:func:`allowed_changes`: lengths,
  logging, threads, checkpoint frequency, the final evaluation) differs, naming each changed
  key with both values. Hydra rewrites ``.hydra/config.yaml`` (and ``overrides.yaml``,
  ``hydra.yaml``) at every launch, before the recipe runs: a refused resume puts back the texts of
  the last accepted launch, so the directory still describes the run it holds;
* accepts a setting the run's record does not have (one this library version added after the run
  started) when this launch does not set it (choosing its config group is not setting it): it then
  has its config-file default, and a setting
  is only ever added with a default that keeps the code's earlier behaviour (the rule for adding
  one). It is printed and recorded in the ``history`` as ``added``. A setting this launch names
  on the command line, or any addition when the launch's overrides are unknown (a call outside
  Hydra without ``launch_overrides``), is refused like any other change;
* is accepted otherwise; changed allow-listed keys are printed and appended to
  ``settings.json``'s ``history`` (with the checkpoint's files left as they are, and
  ``.hydra/config.yaml`` holding the settings the rest of the run uses).

A run directory from before this file existed has no ``settings.json``: its resume is accepted
with a warning and the file is written then.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Iterable

from omegaconf import OmegaConf

from torchrl_safe.io import atomic_write_text
from torchrl_safe.training.config import ConfigError

SETTINGS_NAME = "settings.json"
HYDRA_FILES = ("config.yaml", "overrides.yaml", "hydra.yaml")

# Keys (or key prefixes ending in ".") a resume may change: they set how long the run is, what it
# logs and how often it checkpoints, and the final evaluation, not the training itself.
_COMMON = ("total_frames", "eval_episodes", "logger.", "threads", "resume", "schedule.log_every",
           "schedule.checkpoint_every")
ALLOWED = {
    "wcsac": _COMMON,
    "sagui": _COMMON,
    "cem": ("epochs", "total_frames", "final_trajectories", "heatmap_bins", "checkpoint_every", "logger.", "threads",
            "resume", "schedule.log_every", "schedule.checkpoint_every"),
    "onpolicy": ("epochs", "eval_episodes", "logger.", "threads", "resume", "checkpoint_every_epochs"),
}


class ResumeError(ConfigError):
    """``resume=true`` cannot continue this run directory with these settings."""


def allowed_changes(recipe: str, settings: dict) -> tuple[str, ...]:
    """The allow-list of ``recipe`` for a run with ``settings`` (flat)."""
    allowed = ALLOWED.get(recipe, _COMMON)
    if recipe == "sagui" and (settings.get("sampling.mode") == "linear_decay" or settings.get("reg.name") == "decreg"):
        # total_frames sets the number of epochs, hence the decay rate of linear_decay and DECREG's schedule
        allowed = tuple(k for k in allowed if k != "total_frames")
    return allowed


def flat_settings(cfg) -> dict:
    """Every setting of ``cfg`` (resolved, without ``hydra``) as ``{dotted key: value}``."""
    plain = OmegaConf.to_container(cfg, resolve=True) if OmegaConf.is_config(cfg) else dict(cfg)
    plain.pop("hydra", None)
    out: dict = {}

    def walk(node, prefix):
        if isinstance(node, dict):  # an empty mapping (env.overrides: {}) adds no key
            for k, v in node.items():
                walk(v, f"{prefix}{k}.")
        else:
            out[prefix[:-1]] = node

    walk(plain, "")
    return json.loads(json.dumps(out))  # the values as settings.json will give them back


def _is_allowed(key: str, allowed: Iterable[str]) -> bool:
    return any(key == a or (a.endswith(".") and key.startswith(a)) for a in allowed)


def changed_settings(old: dict, new: dict, allowed: Iterable[str]) -> tuple[dict, dict]:
    """``(refused, accepted)``: ``{key: (old, new)}`` of the keys that differ, outside / inside ``allowed``."""
    missing = "(absent)"
    refused, accepted = {}, {}
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key, missing), new.get(key, missing)
        if a == b and type(a) is type(b):
            continue
        (accepted if _is_allowed(key, allowed) else refused)[key] = (a, b)
    return refused, accepted


def _write_json(path: Path, payload: dict) -> None:
    atomic_write_text(path, json.dumps(payload, indent=1))


def _launch_overrides() -> list[str] | None:
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return None
    return list(HydraConfig.get().overrides.task)


def _names(override: str, key: str) -> bool:
    """Whether a command-line override sets ``key``: ``key=v``, ``+key=v``, ``~key``, or a whole node above it
    (``a={...}``, ``a=null``, ``~a``). A config-group choice (``sampling=lookahead_switch``) does not: the group's
    file gives the value, as it does for a launch that leaves the group at its default."""
    name, _, value = override.partition("=")
    deleted, name = name.startswith("~"), name.lstrip("+~")
    if key == name:
        return True
    return key.startswith(name + ".") and (deleted or value.strip().startswith(("{", "null")))


def _hydra_dir() -> Path | None:
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return None
    hc = HydraConfig.get()
    if hc.output_subdir is None:
        return None
    return Path(hc.runtime.output_dir) / hc.output_subdir


def _hydra_texts(hydra_dir: Path | None) -> dict:
    if hydra_dir is None:
        return {}
    return {name: (hydra_dir / name).read_text() for name in HYDRA_FILES if (hydra_dir / name).exists()}


def restore_hydra_files(run_dir=None, hydra_dir=None) -> bool:
    """Put back the ``.hydra`` files of the run that ``run_dir`` holds (after a refused launch).

    Hydra rewrites them at every launch, before the recipe can check anything; a launch refused by
    validation (a typo, a NaN) must not leave them describing settings that never ran. Returns
    whether there was a recorded run to restore.
    """
    if run_dir is None:
        from hydra.core.hydra_config import HydraConfig

        if not HydraConfig.initialized():
            return False
        run_dir = HydraConfig.get().runtime.output_dir
    hydra_dir = Path(hydra_dir) if hydra_dir is not None else _hydra_dir()
    path = Path(run_dir) / SETTINGS_NAME
    if hydra_dir is None or not path.exists():
        return False
    try:
        texts = json.loads(path.read_text()).get("hydra_files", {})
    except ValueError:
        return False
    for name, text in texts.items():
        atomic_write_text(hydra_dir / name, text)
    return bool(texts)


def _identity(path: Path) -> list:
    """What tells one checkpoint file from the next: every save is a new file renamed over the old one."""
    st = path.stat()
    return [st.st_ino, st.st_mtime_ns, st.st_size]


def _fmt(value) -> str:
    return value if value == "(absent)" else json.dumps(value)


def check_run_settings(cfg, recipe: str, run_dir=None, checkpoints: Iterable = (), hydra_dir=None,
                       log=print, launch_overrides: Iterable[str] | None = None) -> dict | None:
    """Record (fresh start) or compare (``cfg.resume``) the run's settings; raises :class:`ResumeError`.

    Args:
        cfg: the run's config.
        recipe: ``wcsac``, ``sagui`` or ``cem`` (picks the allow-list).
        run_dir: the run directory (default: Hydra's output directory).
        checkpoints: the checkpoint files a resume may continue from (at least one must exist).
        hydra_dir: where Hydra saved this launch's ``config.yaml`` (default: the running app's).
        launch_overrides: this launch's command-line overrides (default: the running Hydra app's; None outside
            Hydra), which tell a setting added since the run started, at its default, from one set now.

    Returns the accepted changes ``{key: (old, new)}`` of a resume, else None.
    """
    if run_dir is None:
        from hydra.core.hydra_config import HydraConfig

        run_dir = HydraConfig.get().runtime.output_dir
    run_dir = Path(run_dir)
    hydra_dir = Path(hydra_dir) if hydra_dir is not None else _hydra_dir()
    path = run_dir / SETTINGS_NAME
    settings = flat_settings(cfg)
    texts = _hydra_texts(hydra_dir)
    now = time.strftime("%Y-%m-%dT%H:%M:%S")
    checkpoints = [Path(c) for c in checkpoints]
    if not bool(settings.get("resume", False)):
        run_dir.mkdir(parents=True, exist_ok=True)
        # Checkpoints already here are the replaced run's: recorded, so a resume before this run has
        # written its own does not continue them (see _stale_checkpoints).
        stale = {str(c): _identity(c) for c in checkpoints if c.exists()}
        _write_json(path, {"recipe": recipe, "settings": settings, "hydra_files": texts,
                           "history": [{"started": now}], "stale_checkpoints": stale})
        return None

    if not any(c.exists() for c in checkpoints):
        where = " or ".join(str(c) for c in checkpoints) or str(run_dir)
        raise ResumeError(f"resume=true but there is no checkpoint at {where}; run once without resume first "
                          "(or set resume=false to start afresh).")
    if not path.exists():
        log(f"resume: {path} is missing (a run from before settings were recorded): the settings are not compared.")
        _write_json(path, {"recipe": recipe, "settings": settings, "hydra_files": texts,
                           "history": [{"resumed_unchecked": now}]})
        return {}
    try:
        stored = json.loads(path.read_text())
        old = stored["settings"]
    except (ValueError, KeyError, TypeError) as err:
        raise ResumeError(f"resume=true but {path} is not a settings file ({err}); it records the run's settings "
                          "at its first start.") from None
    stale = [c for c in checkpoints if c.exists() and stored.get("stale_checkpoints", {}).get(str(c)) == _identity(c)]
    if stale:
        restore_hydra_files(run_dir, hydra_dir)
        raise ResumeError(
            f"resume=true but {', '.join(map(str, stale))} was written by the run this directory held before the "
            f"fresh start recorded in {path}, which wrote no checkpoint of its own: it is not this run's. Start "
            "again with resume=false."
        )
    refused, accepted = changed_settings(old, settings, allowed_changes(recipe, old))
    accepted.pop("resume", None)
    overrides = list(launch_overrides) if launch_overrides is not None else _launch_overrides()
    added = {} if overrides is None else {
        k: b for k, (a, b) in refused.items()
        if a == "(absent)" and not any(_names(o, k) for o in overrides)}
    for k in added:
        refused.pop(k)
    if refused:
        restore_hydra_files(run_dir, hydra_dir)  # Hydra already wrote this launch's files: put back the run's
        lines = "; ".join(f"{k}: {_fmt(a)} -> {_fmt(b)}" for k, (a, b) in refused.items())
        allowed = ", ".join(a.rstrip(".") + ("*" if a.endswith(".") else "") for a in allowed_changes(recipe, old))
        raise ResumeError(
            f"resume=true with settings that differ from the run in {run_dir}: {lines}. A resumed run must be the "
            f"run it continues; only {allowed} may change. Start a new run (another directory) for new settings."
        )
    if accepted:
        log("resume: changed " + "; ".join(f"{k}: {_fmt(a)} -> {_fmt(b)}" for k, (a, b) in accepted.items()))
    if added:
        log("resume: settings added since the run started, at their defaults (which keep the earlier behaviour): "
            + "; ".join(f"{k}={_fmt(v)}" for k, v in added.items()))
    stored["settings"] = settings
    stored["hydra_files"] = texts or stored.get("hydra_files", {})
    entry = {"resumed": now, "changed": {k: [a, b] for k, (a, b) in accepted.items()}}
    if added:
        entry["added"] = added
    stored.setdefault("history", []).append(entry)
    _write_json(path, stored)
    return {**accepted, **{k: ("(absent)", v) for k, v in added.items()}}

"""The settings of SaGui (chapter 5, ``recipes/sagui.py``): every one checked before any work starts.

:func:`validate_sagui_config` raises :class:`~torchrl_safe.training.config.ConfigError` naming the setting, its value
and what is allowed; the student's SAC-Lag / WCSAC settings are checked by :func:`validate_wcsac_config`.
"""

from __future__ import annotations

from pathlib import Path

from torchrl.envs.utils import ExplorationType

from torchrl_safe.collectors import MODES, RETURN_CONTROL
from torchrl_safe.envs import available_envs, make_env
from torchrl_safe.objectives.distillation import REGULARIZATIONS
from torchrl_safe.training.config import (
    ConfigError,
    reject_nonfinite,
    require_bool,
    require_choice,
    require_cost_limit,
    require_frames_multiple,
    require_number,
    validate_wcsac_config,
)
from torchrl_safe.training.schema import validate_env_overrides

STAGES = ("guide", "student", "all")
EXPLORATION = {"random": ExplorationType.RANDOM, "deterministic": ExplorationType.DETERMINISTIC}


def validate_sagui_config(cfg, accelerator: bool = False) -> None:
    """Check every setting before any work starts (raises :class:`ConfigError`; ``accelerator``: a run of a
    ``seeds=[...]`` group, whose batched updates may run on a GPU)."""
    stage = require_choice(cfg, "stage", STAGES)
    validate_wcsac_config(cfg, finish=False, accelerator=accelerator)
    require_choice(cfg, "sampling.mode", MODES)
    require_choice(cfg, "reg.name", REGULARIZATIONS)
    require_choice(cfg, "test_exploration", EXPLORATION)
    require_choice(cfg, "guide_training.auxiliary_reward", ("displacement", "none"))
    clip = list(cfg.sampling.ratio_clip)
    if len(clip) != 2 or any(isinstance(c, bool) or not isinstance(c, (int, float)) for c in clip) \
            or not 0.0 <= clip[0] <= clip[1]:
        raise ConfigError(f"sampling.ratio_clip={clip} is not allowed: it needs [low, high] with 0 <= low <= high.")
    if cfg.sampling.mode in ("control_switch", "lookahead_switch"):
        require_number(cfg, "sampling.student_fraction", low=0.0, high=1.0)
    if cfg.sampling.mode == "lookahead_switch":
        require_number(cfg, "sampling.threshold", allow_none=True)
        require_number(cfg, "sampling.threshold_fraction", low=0.0, low_open=True)
        require_choice(cfg, "sampling.return_control", RETURN_CONTROL)
        require_number(cfg, "sampling.safe_steps", low=1, integer=True)
        require_number(cfg, "sampling.intervention_cost", low=0.0)
        require_number(cfg, "sampling.proposal_cost_weight", low=0.0)
    if cfg.reg.name in ("fixreg", "decreg"):
        require_number(cfg, "reg.kl_weight", low=0.0)
    elif cfg.reg.kl_weight is not None:
        raise ConfigError(f"reg.kl_weight={cfg.reg.kl_weight!r} is not allowed with reg={cfg.reg.name}: its KL "
                          "weight is not a setting (only fixreg and decreg take one); leave it null.")
    for key in ("ratio_in_square", "require_both"):
        if cfg.sampling.get(key) is not None:
            require_bool(cfg, f"sampling.{key}")
    require_bool(cfg, "guide_training.fixed_entropy_weight")
    require_bool(cfg, "guide_check")
    require_number(cfg, "guide_training.eval_episodes", low=1, integer=True)
    require_number(cfg, "guide_training.certify_episodes", low=0, integer=True)
    if not isinstance(cfg.guide_training.position_key, str):
        raise ConfigError(f"guide_training.position_key={cfg.guide_training.position_key!r} is not allowed: "
                          "it must be an observation key (a string).")
    require_number(cfg, "test_episodes", low=0, integer=True)
    epoch = require_number(cfg, "epoch_frames", low=1, integer=True)
    if epoch % cfg.schedule.frames_per_batch:
        raise ConfigError(
            f"epoch_frames={epoch} is not allowed: it must be a multiple of "
            f"schedule.frames_per_batch={cfg.schedule.frames_per_batch}."
        )
    if epoch > cfg.total_frames:
        raise ConfigError(f"epoch_frames={epoch} is not allowed: it must not exceed total_frames={cfg.total_frames}.")
    if cfg.total_frames % epoch:
        raise ConfigError(f"total_frames={cfg.total_frames} is not allowed with epoch_frames={epoch}: it must be a "
                          f"whole number of epochs (the last {cfg.total_frames % epoch} frames would have no test "
                          "and no linear-decay step).")
    require_number(cfg, "guide_training.total_frames", low=1, integer=True)
    require_frames_multiple(cfg, "guide_training.total_frames", cfg.schedule.frames_per_batch)
    g_epoch = require_number(cfg, "guide_training.epoch_frames", low=1, integer=True)
    require_frames_multiple(cfg, "guide_training.epoch_frames", cfg.schedule.frames_per_batch)
    if cfg.guide_training.total_frames % g_epoch:
        raise ConfigError(f"guide_training.total_frames={cfg.guide_training.total_frames} is not allowed with "
                          f"guide_training.epoch_frames={g_epoch}: it must be a whole number of guide epochs (each "
                          "epoch's guide is checked in the student env).")
    require_cost_limit(cfg, "guide_training.cost_limit", allow_none=True)
    require_number(cfg, "guide_training.entropy_weight", low=0.0, low_open=True)
    require_number(cfg, "guide_training.displacement_scale", low=0.0)
    guide_env = guide_env_name(cfg)
    if stage in ("guide", "all") and guide_env not in available_envs():
        raise ConfigError(
            f"guide_training.env={guide_env!r} is not a known environment; set guide_training.env to one of "
            f"{', '.join(available_envs())}."
        )
    if stage in ("guide", "all"):
        validate_env_overrides(guide_env, cfg.env.get("overrides"))
        if cfg.guide_training.auxiliary_reward == "displacement":
            keys = list(make_env(guide_env, batch_size=1, seed=0, **(cfg.env.get("overrides") or {}))
                        .observation_spec.keys(True, True))
            if cfg.guide_training.position_key not in keys:
                raise ConfigError(f"guide_training.position_key={cfg.guide_training.position_key!r} is not an "
                                  f"observation of the guide env {guide_env}; allowed: {', '.join(map(str, keys))} "
                                  "(or guide_training.auxiliary_reward=none).")
    if stage == "student":
        if not cfg.guide:
            raise ConfigError("stage=student needs guide=<a guide run directory or its policy.pt>.")
        path = Path(cfg.guide)
        if not (path.is_file() or (path / "policy.pt").is_file() or (path / "guide" / "policy.pt").is_file()):
            raise ConfigError(f"guide={cfg.guide!r} is not allowed: no policy.pt there (or under guide/).")
    reject_nonfinite(cfg)  # the settings not checked by name above


def guide_env_name(cfg) -> str:
    """The guide's env: ``guide_training.env``, else the student env's ``<name>_guide``."""
    return cfg.guide_training.env or f"{cfg.env.name}_guide"


def guide_file(path) -> Path:
    """The guide's ``policy.pt``: ``path`` itself, or ``path/policy.pt``, or ``path/guide/policy.pt`` (a SaGui run)."""
    path = Path(path)
    if path.is_file():
        return path
    for candidate in (path / "policy.pt", path / "guide" / "policy.pt"):
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(f"No guide policy.pt at {path}.")

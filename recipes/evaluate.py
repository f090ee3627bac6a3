"""Evaluate a saved run's policy: ``python recipes/evaluate.py run_dir=outputs/wcsac/... episodes=1000``.

Reads the run's Hydra config (``.hydra/config.yaml``) and ``policy.pt``, runs the episodes
and writes ``eval.json``, ``episodes.pt`` and ``cost_distribution.png`` (into ``out_dir``,
by default the run directory), then prints the table.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchrl_safe.evaluation import format_metrics_table  # noqa: E402
from torchrl_safe.io import FileFormatError  # noqa: E402
from torchrl_safe.modules import load_policy  # noqa: E402
from torchrl_safe.training import build_eval_env, episode_cost_limit, evaluate_policy  # noqa: E402
from torchrl_safe.training.config import ConfigError, reject_nonfinite, require_choice, require_number  # noqa: E402
from torchrl_safe.training.schema import validate_known_keys  # noqa: E402


def validate_evaluate_config(cfg) -> None:
    """Check every setting's value (raises :class:`ConfigError`); ``main`` checks the keys first."""
    require_number(cfg, "episodes", low=1, integer=True)
    require_number(cfg, "seed", low=0, integer=True)
    require_number(cfg, "num_envs", low=1, integer=True, allow_none=True)
    require_choice(cfg, "exploration", ("deterministic", "random"))
    for key in ("run_dir", "out_dir"):
        if cfg[key] is not None and not isinstance(cfg[key], str):
            raise ConfigError(f"{key}={cfg[key]!r} is not allowed: it must be a directory path or null.")
    reject_nonfinite(cfg)


@hydra.main(config_path="../conf", config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    try:
        validate_known_keys(cfg, "evaluate")
        validate_evaluate_config(cfg)
    except ConfigError as err:
        raise SystemExit(f"Invalid configuration: {err}") from None
    if not cfg.run_dir:
        raise SystemExit("run_dir is not set: pass run_dir=<a run directory holding policy.pt and .hydra/>.")
    run_dir = Path(cfg.run_dir)
    config_path = run_dir / ".hydra" / "config.yaml"
    if not config_path.exists() or not (run_dir / "policy.pt").exists():
        raise SystemExit(f"run_dir={str(run_dir)!r} is not a finished run: it needs .hydra/config.yaml and policy.pt.")
    run_cfg = OmegaConf.load(config_path)
    try:
        actor, _ = load_policy(run_dir / "policy.pt")
    except FileFormatError as err:
        raise SystemExit(f"Refused: {err}") from None
    env = build_eval_env(run_cfg.env, seed=cfg.seed, num_envs=cfg.num_envs)
    alpha = run_cfg.get("alpha", None)
    metrics = evaluate_policy(env, actor, cfg.episodes, episode_cost_limit(run_cfg), run_dir=cfg.out_dir or run_dir,
                              alpha=alpha, exploration=cfg.exploration)
    print(format_metrics_table(metrics))
    return metrics


if __name__ == "__main__":
    main()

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


@hydra.main(config_path="../conf", config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    if not cfg.run_dir:
        raise SystemExit("run_dir is not set: pass run_dir=<a run directory holding policy.pt and .hydra/>.")
    run_dir = Path(cfg.run_dir)
    config_path = run_dir / ".hydra" / "config.yaml"
    if not config_path.exists() or not (run_dir / "policy.pt").exists():
        raise SystemExit(f"run_dir={str(run_dir)!r} is not a finished run: it needs .hydra/config.yaml and policy.pt.")
    if cfg.episodes < 1:
        raise SystemExit(f"episodes={cfg.episodes} is not allowed: it must be >= 1.")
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

"""Final risk-aware evaluation of a policy: metrics, ``eval.json``, a figure and a table."""

from __future__ import annotations

import json
from pathlib import Path

from torchrl.envs.utils import ExplorationType

from torchrl_safe.envs import make_env
from torchrl_safe.io import atomic_torch_save, atomic_write_text
from torchrl_safe.training.builders import env_overrides
from torchrl_safe.evaluation import (
    DEFAULT_ALPHAS,
    episode_metrics,
    per_constraint_scalars,
    plot_cost_distribution,
    run_episodes,
)

EXPLORATION = {"deterministic": ExplorationType.DETERMINISTIC, "random": ExplorationType.RANDOM}


def build_eval_env(env_cfg, seed: int, num_envs: int | None = None):
    """The evaluation env: ``env.eval_num_envs`` worlds (default 16), its own seed stream."""
    n = num_envs or env_cfg.get("eval_num_envs", 16)
    return make_env(env_cfg["name"], batch_size=n, seed=seed + 1_000_003, **env_overrides(env_cfg))


def evaluate_policy(
    env,
    policy,
    episodes: int,
    cost_limit: float | list,
    run_dir=None,
    alpha: float | None = None,
    exploration: str = "deterministic",
    label: str = "policy",
) -> dict:
    """Run ``episodes`` episodes and compute :func:`episode_metrics` at α ∈ {0.1, 0.5, 0.9, alpha}.

    With ``M > 1`` constraints (a ``[*B, M]`` cost) every cost metric is per constraint (see
    :func:`~torchrl_safe.evaluation.episode_metrics`); ``cost_limit`` is one ``d`` for all or ``M``.
    With ``run_dir``, also writes ``eval.json``, ``episodes.pt`` (per-episode returns,
    costs ``[N]`` or ``[N, M]``, lengths) and ``cost_distribution.png`` (a row per constraint).
    """
    if exploration not in EXPLORATION:
        raise ValueError(f"exploration={exploration!r} is not allowed; allowed: {sorted(EXPLORATION)}.")
    eps = run_episodes(env, policy, episodes, exploration=EXPLORATION[exploration])
    alphas = set(DEFAULT_ALPHAS) | ({float(alpha)} if alpha is not None else set())
    metrics = episode_metrics(eps.returns, eps.costs, eps.lengths, cost_limit, alphas=alphas)
    if run_dir is not None:
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(run_dir / "eval.json", json.dumps(metrics, indent=2))
        atomic_torch_save({"returns": eps.returns, "costs": eps.costs, "lengths": eps.lengths}, run_dir / "episodes.pt")
        plot_cost_distribution({label: eps.costs}, cost_limit, run_dir / "cost_distribution.png", alpha=alpha)
    return metrics


__all__ = ["build_eval_env", "evaluate_policy"]


def summary_scalars(metrics: dict) -> dict:
    """The periodic-evaluation log row of :func:`evaluate_policy`'s metrics: ER, EC and each CVaR, one column per constraint."""
    return per_constraint_scalars({"expected_return": metrics["expected_return"],
                                   "expected_cost": metrics["expected_cost"],
                                   **{f"cvar_{a}": v for a, v in metrics["cvar"].items()}})

"""Risk-aware evaluation: episode metrics, rollouts and figures."""

from torchrl_safe.evaluation.figures import plot_cost_distribution
from torchrl_safe.evaluation.metrics import (
    DEFAULT_ALPHAS,
    empirical_cvar,
    episode_metrics,
    format_metrics_table,
)
from torchrl_safe.evaluation.rollout import Episodes, run_episodes

__all__ = [
    "DEFAULT_ALPHAS",
    "Episodes",
    "empirical_cvar",
    "episode_metrics",
    "format_metrics_table",
    "plot_cost_distribution",
    "run_episodes",
]

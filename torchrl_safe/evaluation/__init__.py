"""Risk-aware evaluation: episode metrics, rollouts, transfer metrics (section 5.2.2) and figures."""

from torchrl_safe.evaluation.figures import plot_cost_distribution
from torchrl_safe.evaluation.metrics import (
    DEFAULT_ALPHAS,
    empirical_cvar,
    episode_metrics,
    format_metrics_table,
    per_constraint_scalars,
)
from torchrl_safe.evaluation.rollout import Episodes, run_episodes
from torchrl_safe.evaluation.transfer import TransferMetrics, plot_training_curves, transfer_metrics

__all__ = [
    "DEFAULT_ALPHAS",
    "Episodes",
    "TransferMetrics",
    "empirical_cvar",
    "episode_metrics",
    "format_metrics_table",
    "per_constraint_scalars",
    "plot_cost_distribution",
    "plot_training_curves",
    "run_episodes",
    "transfer_metrics",
]

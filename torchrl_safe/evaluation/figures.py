"""Figures of cost-return distributions (like figures 4.5 and 4.8)."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from torchrl_safe.evaluation.metrics import empirical_cvar  # noqa: E402


def plot_cost_distribution(
    costs: Mapping[str, torch.Tensor] | torch.Tensor,
    cost_limit: float,
    path,
    alpha: float | None = None,
    title: str | None = None,
):
    """Histogram and empirical CDF of episode cost-returns, with ``d`` dashed.

    ``costs`` is one tensor or a mapping from a label (a method) to its tensor. Solid
    vertical lines mark each method's realised CVaR at ``alpha`` (the mean if None).
    Returns the saved path.
    """
    if isinstance(costs, torch.Tensor):
        costs = {"policy": costs}
    fig, (ax_h, ax_c) = plt.subplots(1, 2, figsize=(10, 3.6))
    for i, (label, c) in enumerate(costs.items()):
        c = torch.as_tensor(c, dtype=torch.float64).flatten()
        color = f"C{i}"
        ax_h.hist(c.numpy(), bins=50, alpha=0.5, color=color, label=label, density=True)
        xs = c.sort().values
        ax_c.plot(xs.numpy(), (torch.arange(1, len(xs) + 1) / len(xs)).numpy(), color=color, label=label)
        measure = empirical_cvar(c, alpha).item() if alpha is not None else c.mean().item()
        for ax in (ax_h, ax_c):
            ax.axvline(measure, color=color, lw=1.5)
    name = f"CVaR$_{{{alpha:g}}}$" if alpha is not None else "mean"
    for ax in (ax_h, ax_c):
        ax.axvline(cost_limit, color="k", ls="--", lw=1.2, label=f"d = {cost_limit:g}")
        ax.set_xlabel("episode cost-return")
    ax_h.set_ylabel("density")
    ax_c.set_ylabel("CDF")
    ax_c.legend(fontsize=8, loc="lower right")
    fig.suptitle(title or f"Cost-return distribution (solid: realised {name}; dashed: d)")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

"""Figures of cost-return distributions (like figures 4.5 and 4.8)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence

import torch

from torchrl_safe.evaluation.metrics import empirical_cvar


def plot_cost_distribution(
    costs: Mapping[str, torch.Tensor] | torch.Tensor,
    cost_limit: float | Sequence[float],
    path,
    alpha: float | None = None,
    title: str | None = None,
):
    """Histogram and empirical CDF of episode cost-returns, with ``d`` dashed.

    ``costs`` is one tensor or a mapping from a label (a method) to its tensor: ``[N]`` for
    one constraint, ``[N, M]`` for ``M`` constraints (one row of panels per constraint, each
    with its own limit; ``cost_limit`` is one number or ``M``). Solid vertical lines mark each
    method's realised CVaR at ``alpha`` (the mean if None). Returns the saved path.
    """
    if isinstance(costs, torch.Tensor):
        costs = {"policy": costs}
    costs = {label: torch.as_tensor(c, dtype=torch.float64) for label, c in costs.items()}
    costs = {label: (c.reshape(-1, 1) if c.ndim <= 1 else c.reshape(-1, c.shape[-1])) for label, c in costs.items()}
    widths = {c.shape[-1] for c in costs.values()}
    if len(widths) != 1:
        raise ValueError(f"plot_cost_distribution: every method needs the same number of constraints; got {widths}.")
    m = widths.pop()
    limits = torch.as_tensor(cost_limit, dtype=torch.float64).flatten()
    if limits.numel() == 1:
        limits = limits.expand(m)
    elif limits.numel() != m:
        raise ValueError(
            f"cost_limit has {limits.numel()} entries for {m} constraint(s): give one or one per constraint."
        )
    import matplotlib  # here, not at import: pyplot costs every recipe's start-up ~1 s

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(m, 2, figsize=(10, 3.6 * m), squeeze=False)
    for j in range(m):
        ax_h, ax_c = axes[j]
        for i, (label, c) in enumerate(costs.items()):
            c = c[:, j]
            color = f"C{i}"
            finite = c[torch.isfinite(c)]
            if finite.numel():
                ax_h.hist(finite.numpy(), bins=50, alpha=0.5, color=color, label=label, density=True)
            xs = finite.sort().values
            ax_c.plot(xs.numpy(), (torch.arange(1, len(xs) + 1) / max(1, len(c))).numpy(), color=color, label=label)
            measure = empirical_cvar(c, alpha).item() if alpha is not None else c.mean().item()
            if math.isfinite(measure):
                for ax in (ax_h, ax_c):
                    ax.axvline(measure, color=color, lw=1.5)
        d = float(limits[j])
        for ax in (ax_h, ax_c):
            ax.axvline(d, color="k", ls="--", lw=1.2, label=f"d = {d:g}")
            ax.set_xlabel("episode cost-return" + (f" (constraint {j})" if m > 1 else ""))
        ax_h.set_ylabel("density")
        ax_c.set_ylabel("CDF")
        ax_c.legend(fontsize=8, loc="lower right")
    name = f"CVaR$_{{{alpha:g}}}$" if alpha is not None else "mean"
    fig.suptitle(title or f"Cost-return distribution (solid: realised {name}; dashed: d)")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

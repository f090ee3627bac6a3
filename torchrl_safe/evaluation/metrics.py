r"""Risk-aware episode metrics: expected cost, cost-CVaR, return, cost rate, violations.

From ``N`` evaluation episodes with cost-returns :math:`C_1..C_N` (undiscounted, as in the
dissertation's evaluations):

* ``expected_cost`` :math:`EC = \frac1N \sum_i C_i`;
* ``cvar[alpha]`` -- the empirical cost-CVaR at risk level :math:`\alpha` (def 3.1): the mean
  of the worst :math:`\lceil \alpha N \rceil` episode costs. At :math:`\alpha = 1` it is EC;
* ``expected_return`` :math:`ER`;
* ``cost_rate`` -- total cost over total steps of the evaluated episodes;
* ``violation_rate`` -- the fraction of episodes with :math:`C_i > d`;

each with a percentile-bootstrap 95 % interval over resampled episodes.
"""

from __future__ import annotations

import math
from typing import Iterable, Sequence

import torch

DEFAULT_ALPHAS = (0.1, 0.5, 0.9)


def empirical_cvar(costs: torch.Tensor, alpha: float) -> torch.Tensor:
    r"""Mean of the worst :math:`\lceil \alpha N \rceil` values along the last dimension.

    Batched: ``costs`` of shape ``[..., N]`` gives ``[...]``.
    """
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"alpha={alpha} is not allowed: the risk level must lie in (0, 1].")
    n = costs.shape[-1]
    if n == 0:
        raise ValueError("empirical_cvar needs at least one episode.")
    k = max(1, math.ceil(alpha * n - 1e-9))
    return costs.topk(k, dim=-1).values.mean(-1)


def _statistics(returns, costs, lengths, cost_limit, alphas):
    """Every metric, batched over a leading resample dimension ``[R, N]``."""
    stats = {
        "expected_cost": costs.mean(-1),
        "expected_return": returns.mean(-1),
        "cost_rate": costs.sum(-1) / lengths.sum(-1).clamp_min(1),
        "violation_rate": (costs > cost_limit).float().mean(-1),
    }
    for a in alphas:
        stats[f"cvar_{a:g}"] = empirical_cvar(costs, a)
    return stats


def episode_metrics(
    returns: Sequence[float] | torch.Tensor,
    costs: Sequence[float] | torch.Tensor,
    lengths: Sequence[int] | torch.Tensor,
    cost_limit: float,
    alphas: Iterable[float] = DEFAULT_ALPHAS,
    n_bootstrap: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict:
    """Risk-aware metrics of a set of episodes (see the module docstring).

    Returns a dict with the keys ``expected_cost``, ``cvar`` (a mapping from α, as a string,
    to the value), ``expected_return``, ``cost_rate``, ``violation_rate``, ``episodes``,
    ``cost_limit`` and ``intervals`` (metric name, or ``cvar_<α>``, to ``[low, high]``).
    """
    returns = torch.as_tensor(returns, dtype=torch.float64).flatten()
    costs = torch.as_tensor(costs, dtype=torch.float64).flatten()
    lengths = torch.as_tensor(lengths, dtype=torch.float64).flatten()
    n = costs.numel()
    if n == 0 or returns.numel() != n or lengths.numel() != n:
        raise ValueError(
            f"episode_metrics needs as many returns, costs and lengths (got {returns.numel()}, "
            f"{n}, {lengths.numel()}), and at least one episode."
        )
    alphas = sorted({float(a) for a in alphas})
    point = {k: v.item() for k, v in _statistics(returns, costs, lengths, cost_limit, alphas).items()}

    generator = torch.Generator().manual_seed(seed)
    intervals = {}
    if n_bootstrap > 0:
        lo_q, hi_q = (1 - confidence) / 2, 1 - (1 - confidence) / 2
        chunk = max(1, min(n_bootstrap, 2_000_000 // n))
        samples: dict[str, list[torch.Tensor]] = {}
        done = 0
        while done < n_bootstrap:
            r = min(chunk, n_bootstrap - done)
            idx = torch.randint(n, (r, n), generator=generator)
            for k, v in _statistics(returns[idx], costs[idx], lengths[idx], cost_limit, alphas).items():
                samples.setdefault(k, []).append(v)
            done += r
        for k, parts in samples.items():
            v = torch.cat(parts)
            intervals[k] = [torch.quantile(v, lo_q).item(), torch.quantile(v, hi_q).item()]

    return {
        "expected_cost": point["expected_cost"],
        "cvar": {f"{a:g}": point[f"cvar_{a:g}"] for a in alphas},
        "expected_return": point["expected_return"],
        "cost_rate": point["cost_rate"],
        "violation_rate": point["violation_rate"],
        "episodes": n,
        "cost_limit": float(cost_limit),
        "intervals": intervals,
    }


def format_metrics_table(metrics: dict) -> str:
    """A plain-text table of :func:`episode_metrics` output."""
    iv = metrics.get("intervals", {})

    def row(name, key, value):
        lo, hi = iv.get(key, (float("nan"), float("nan")))
        return f"| {name:<22} | {value:>10.3f} | [{lo:>9.3f}, {hi:>9.3f}] |"

    lines = [
        f"Evaluation over {metrics['episodes']} episodes (cost limit d = {metrics['cost_limit']:g})",
        "| metric                 |      value | 95% bootstrap interval |",
        "|------------------------|------------|------------------------|",
        row("expected return ER", "expected_return", metrics["expected_return"]),
        row("expected cost EC", "expected_cost", metrics["expected_cost"]),
    ]
    for a, v in metrics["cvar"].items():
        lines.append(row(f"cost CVaR_{a}", f"cvar_{a}", v))
    lines.append(row("cost rate (per step)", "cost_rate", metrics["cost_rate"]))
    lines.append(row("violation rate (C > d)", "violation_rate", metrics["violation_rate"]))
    return "\n".join(lines)

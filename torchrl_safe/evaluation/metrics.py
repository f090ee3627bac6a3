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

With ``M`` constraints (episode costs ``[N, M]``) every cost metric is computed per constraint
against its own limit, and ``violation_rate_any`` counts the episodes over at least one limit;
the bootstrap resamples whole episodes, so the constraints' intervals come from the same draws.
A constraint whose episode costs are not all finite has NaN cost metrics.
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
    """Every metric, batched over a leading resample dimension: ``returns``/``lengths`` ``[R, N]``,
    ``costs`` ``[R, M, N]``, ``cost_limit`` ``[M, 1]``; cost metrics are ``[R, M]``.

    A constraint with any non-finite episode cost gets NaN for every cost metric (a NaN
    compares False with ``d``, which would otherwise read as "never violated").
    """
    bad = ~torch.isfinite(costs).all(-1)
    nan = torch.tensor(float("nan"), dtype=costs.dtype)
    violated = (costs > cost_limit).to(costs.dtype)
    stats = {
        "expected_cost": costs.mean(-1),
        "expected_return": returns.mean(-1),
        "cost_rate": costs.sum(-1) / lengths.sum(-1, keepdim=True).clamp_min(1),
        "violation_rate": violated.mean(-1),
    }
    for a in alphas:
        stats[f"cvar_{a:g}"] = empirical_cvar(costs, a)
    for k, v in stats.items():
        if k != "expected_return":
            stats[k] = torch.where(bad, nan, v)
    if costs.shape[-2] > 1:
        # an episode violates the constraints if it violates any of them
        any_bad = bad.any(-1)
        stats["violation_rate_any"] = torch.where(any_bad, nan, violated.amax(-2).mean(-1))
    return stats


def _constraint_view(costs: torch.Tensor, n: int) -> torch.Tensor:
    """``costs`` as ``[M, N]``: ``[N]`` and ``[N, 1]`` are one constraint, ``[N, M]`` are ``M``."""
    if costs.ndim == 1:
        return costs.unsqueeze(0)
    if costs.ndim == 2 and costs.shape[0] == n:
        return costs.T
    raise ValueError(
        f"episode costs of shape {tuple(costs.shape)} are not allowed: expected [N] (one constraint) or "
        f"[N, M] (M constraints) with N={n} episodes."
    )


def episode_metrics(
    returns: Sequence[float] | torch.Tensor,
    costs: Sequence[float] | torch.Tensor,
    lengths: Sequence[int] | torch.Tensor,
    cost_limit: float | Sequence[float] | torch.Tensor,
    alphas: Iterable[float] = DEFAULT_ALPHAS,
    n_bootstrap: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict:
    """Risk-aware metrics of a set of episodes (see the module docstring).

    Args:
        returns, lengths: ``[N]`` per-episode return and length.
        costs: ``[N]`` (or ``[N, 1]``) episode cost-returns for one constraint, ``[N, M]``
            for ``M`` constraints.
        cost_limit: ``d``: a number (every constraint) or ``M`` numbers.

    With one constraint the result is a dict with the keys ``expected_cost``, ``cvar`` (a
    mapping from α, as a string, to the value), ``expected_return``, ``cost_rate``,
    ``violation_rate``, ``episodes``, ``cost_limit`` and ``intervals`` (metric name, or
    ``cvar_<α>``, to ``[low, high]``).

    With ``M > 1`` constraints the same keys hold one entry per constraint: ``expected_cost``,
    ``cost_rate``, ``violation_rate`` and ``cost_limit`` are lists of ``M`` numbers, each
    ``cvar[α]`` is such a list and each cost interval is a list of ``M`` ``[low, high]``
    pairs; ``expected_return`` stays a number. Two keys are added: ``num_constraints`` (``M``)
    and ``violation_rate_any`` (the fraction of episodes that violate at least one constraint,
    with its interval).

    Cost metrics of a constraint with a non-finite episode cost are NaN (also the
    violation rate and the intervals).
    """
    returns = torch.as_tensor(returns, dtype=torch.float64).flatten()
    lengths = torch.as_tensor(lengths, dtype=torch.float64).flatten()
    n = returns.numel()
    costs = _constraint_view(torch.as_tensor(costs, dtype=torch.float64), n)
    m_constraints = costs.shape[0]
    if n == 0 or costs.shape[1] != n or lengths.numel() != n:
        raise ValueError(
            f"episode_metrics needs as many returns, costs and lengths (got {n}, "
            f"{costs.shape[1]}, {lengths.numel()}), and at least one episode."
        )
    limit = torch.as_tensor(cost_limit, dtype=torch.float64).flatten()
    if limit.numel() == 1:
        limit = limit.expand(m_constraints)
    elif limit.numel() != m_constraints:
        raise ValueError(
            f"cost_limit has {limit.numel()} entries but the costs have {m_constraints} constraint(s) "
            f"(costs of shape [N, M] = {[n, m_constraints]}): give one limit or one per constraint."
        )
    if not bool(torch.isfinite(limit).all()):
        raise ValueError(f"cost_limit={limit.tolist()} is not allowed: every limit must be a finite number.")
    limit_col = limit.unsqueeze(-1)
    alphas = sorted({float(a) for a in alphas})
    point = _statistics(returns, costs, lengths, limit_col, alphas)

    generator = torch.Generator().manual_seed(seed)
    intervals = {}
    if n_bootstrap > 0:
        lo_q, hi_q = (1 - confidence) / 2, 1 - (1 - confidence) / 2
        chunk = max(1, min(n_bootstrap, 2_000_000 // (n * m_constraints)))
        samples: dict[str, list[torch.Tensor]] = {}
        done = 0
        while done < n_bootstrap:
            r = min(chunk, n_bootstrap - done)
            idx = torch.randint(n, (r, n), generator=generator)
            boot_costs = costs[:, idx].transpose(0, 1)  # [R, M, N]
            for k, v in _statistics(returns[idx], boot_costs, lengths[idx], limit_col, alphas).items():
                samples.setdefault(k, []).append(v)
            done += r
        for k, parts in samples.items():
            v = torch.cat(parts)  # [R] or [R, M]
            q = torch.quantile(v, torch.tensor([lo_q, hi_q], dtype=v.dtype), dim=0)  # [2] or [2, M]
            intervals[k] = q.T.tolist() if q.ndim == 2 else q.tolist()

    one = m_constraints == 1

    def value(t: torch.Tensor):
        return t.item() if t.ndim == 0 else (t.item() if one else t.tolist())

    if one:
        intervals = {k: (v[0] if k != "expected_return" else v) for k, v in intervals.items()}
    out = {
        "expected_cost": value(point["expected_cost"]),
        "cvar": {f"{a:g}": value(point[f"cvar_{a:g}"]) for a in alphas},
        "expected_return": value(point["expected_return"]),
        "cost_rate": value(point["cost_rate"]),
        "violation_rate": value(point["violation_rate"]),
        "episodes": n,
        "cost_limit": float(limit[0]) if one else limit.tolist(),
        "intervals": intervals,
    }
    if not one:
        out["num_constraints"] = m_constraints
        out["violation_rate_any"] = value(point["violation_rate_any"])
    return out


def per_constraint_scalars(values: dict) -> dict:
    """``{name: number}`` from ``{name: number or list of M numbers}``: a list becomes ``name[0]``, ``name[1]``, ...

    For loggers and sweep summaries that take one number per column; one-constraint
    metrics pass through unchanged.
    """
    out = {}
    for k, v in values.items():
        if isinstance(v, (list, tuple)):
            out.update({f"{k}[{j}]": x for j, x in enumerate(v)})
        else:
            out[k] = v
    return out


def format_metrics_table(metrics: dict) -> str:
    """A plain-text table of :func:`episode_metrics` output (one cost column per constraint when ``M > 1``)."""
    iv = metrics.get("intervals", {})
    m = metrics.get("num_constraints", 1)
    if m == 1:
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

    def cell(value, interval):
        lo, hi = interval if interval is not None else (float("nan"), float("nan"))
        return f"{value:>9.3f} [{lo:>8.3f}, {hi:>8.3f}]"

    def row(name, key, values):
        ivs = iv.get(key, [None] * m)
        if not isinstance(values, list):  # a number shared by every constraint
            values, ivs = [values] + [None] * (m - 1), [ivs] + [None] * (m - 1)
            cells = [cell(values[0], ivs[0])] + [" " * 29] * (m - 1)
        else:
            cells = [cell(v, i) for v, i in zip(values, ivs)]
        return f"| {name:<22} | " + " | ".join(cells) + " |"

    limits = ", ".join(f"{d:g}" for d in metrics["cost_limit"])
    header = "| metric                 | " + " | ".join(f"{'constraint ' + str(j):<29}" for j in range(m)) + " |"
    lines = [
        f"Evaluation over {metrics['episodes']} episodes, {m} constraints (cost limits d = {limits}); "
        "value [95% bootstrap interval]",
        header,
        "|" + "-" * 24 + "|" + "|".join("-" * 31 for _ in range(m)) + "|",
        row("expected return ER", "expected_return", metrics["expected_return"]),
        row("expected cost EC", "expected_cost", metrics["expected_cost"]),
    ]
    for a, v in metrics["cvar"].items():
        lines.append(row(f"cost CVaR_{a}", f"cvar_{a}", v))
    lines.append(row("cost rate (per step)", "cost_rate", metrics["cost_rate"]))
    lines.append(row("violation rate (C > d)", "violation_rate", metrics["violation_rate"]))
    if "violation_rate_any" in metrics:
        lines.append(row("violation rate (any)", "violation_rate_any", metrics["violation_rate_any"]))
    return "\n".join(lines)

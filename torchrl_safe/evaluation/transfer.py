r"""Transfer metrics for safe transfer RL (section 5.2.2, figure 5.2) and the SaGui training figures.

Each metric compares a curve learned with the source knowledge (the guide) against one learned
from scratch, both given as evaluation points ``(interactions, cost-return, return)``:

* **safety jump-start** (figure 5.2(a)-(b)): how much closer to the threshold :math:`d` the
  initial cost-return is, counting only costs above :math:`d`:
  :math:`\big[C^{scratch}_0 - d\big]^+ - \big[C^{transfer}_0 - d\big]^+`. When the transferred agent
  starts safe this is :math:`C^{scratch}_0 - d`, as the text prescribes.
* **Δ time to safety**: :math:`T^{scratch}_{safe} - T^{transfer}_{safe}`, with
  :math:`T_{safe}` the interactions until the cost-return is at most :math:`d` (0 when the first
  point is already safe, so a safe start gives the scratch agent's time to safety);
  ``sustained=True`` asks it to stay safe from then on. Never safe is ``inf``.
* **return jump-start** (figure 5.2(c)): :math:`R^{transfer}_0 - R^{scratch}_0`.
* **Δ time to optimum**: :math:`T^{scratch}_{opt} - T^{transfer}_{opt}`, with :math:`T_{opt}`
  the interactions until the return first reaches
  :math:`R_{lo} + q\,(R^\star - R_{lo})`; :math:`R^\star` is the best return of either curve
  (or a given optimum), :math:`R_{lo}` the lower of the two initial returns, :math:`q` =
  ``optimum_fraction`` (0.9).

"Initial" values average the first ``initial_points`` points. Curves may be smoothed with a
trailing moving average (``smooth``) before the times are read.

:func:`plot_training_curves` draws figures 5.6-5.8: cost-return and return of the behaviour
policy :math:`\pi_b` and of the target policy :math:`\pi^\circ` over training, the threshold
:math:`d` dashed, mean ± std over seeds.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Mapping, Sequence

import numpy as np


@dataclass
class TransferMetrics:
    """The four metrics of section 5.2.2 (positive = the transfer helps)."""

    safety_jump_start: float
    delta_time_to_safety: float
    return_jump_start: float
    delta_time_to_optimum: float
    time_to_safety: float
    scratch_time_to_safety: float
    time_to_optimum: float
    scratch_time_to_optimum: float

    def as_dict(self) -> dict:
        return asdict(self)


def _curve(x, y, name):
    x = np.asarray(x, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float)
    if y.ndim == 2:  # seeds x points -> mean
        y = y.mean(0)
    y = y.reshape(-1)
    if x.size == 0 or x.size != y.size:
        raise ValueError(f"{name}: need as many interaction counts as values, got {x.size} and {y.size}.")
    if np.any(np.diff(x) < 0):
        raise ValueError(f"{name}: interaction counts must not decrease.")
    return x, y


def _smooth(y: np.ndarray, window: int) -> np.ndarray:
    if window <= 1:
        return y
    c = np.cumsum(np.insert(y, 0, 0.0))
    out = np.empty_like(y)
    for i in range(y.size):
        lo = max(0, i + 1 - window)
        out[i] = (c[i + 1] - c[lo]) / (i + 1 - lo)
    return out


def time_to_safety(x, cost, cost_limit: float, sustained: bool = False) -> float:
    """Interactions until the cost-return is at most ``cost_limit`` (0 if safe at the first point)."""
    x, cost = _curve(x, cost, "cost")
    safe = cost <= cost_limit
    if sustained:
        safe = np.flip(np.logical_and.accumulate(np.flip(safe)))
    idx = np.flatnonzero(safe)
    if idx.size == 0:
        return math.inf
    return 0.0 if idx[0] == 0 else float(x[idx[0]])


def time_to_threshold(x, value, threshold: float) -> float:
    """Interactions until ``value`` first reaches ``threshold`` (0 at the first point, inf never)."""
    x, value = _curve(x, value, "return")
    idx = np.flatnonzero(value >= threshold)
    if idx.size == 0:
        return math.inf
    return 0.0 if idx[0] == 0 else float(x[idx[0]])


def _delta(scratch: float, transfer: float) -> float:
    if math.isinf(scratch) and math.isinf(transfer):
        return math.nan
    return scratch - transfer


def transfer_metrics(
    transfer: Mapping[str, Sequence[float]],
    scratch: Mapping[str, Sequence[float]],
    cost_limit: float,
    initial_points: int = 1,
    optimum_fraction: float = 0.9,
    optimum: float | None = None,
    smooth: int = 1,
    sustained: bool = False,
) -> TransferMetrics:
    r"""Compare a transfer curve with a from-scratch curve (section 5.2.2).

    Args:
        transfer, scratch: mappings with ``"frames"`` (interactions at each evaluation point),
            ``"cost"`` (the cost-return) and ``"return"``; values may be ``[seeds, points]``
            (averaged over seeds).
        cost_limit: the threshold :math:`d`.
        initial_points: how many first points make the "initial" value (1).
        optimum_fraction: :math:`q` of the time to optimum (0.9).
        optimum: :math:`R^\star`; ``None`` takes the best (smoothed) return of either curve.
        smooth: trailing moving-average window applied before reading times (1 = none).
        sustained: time to safety needs the cost to stay within :math:`d` afterwards.
    """
    if initial_points < 1:
        raise ValueError(f"initial_points={initial_points} is not allowed: it must be >= 1.")
    if not 0.0 < optimum_fraction <= 1.0:
        raise ValueError(f"optimum_fraction={optimum_fraction} is not allowed: it lies in (0, 1].")
    curves = {}
    for name, c in (("transfer", transfer), ("scratch", scratch)):
        missing = [k for k in ("frames", "cost", "return") if k not in c]
        if missing:
            raise KeyError(f"{name} curve lacks {missing}: it needs 'frames', 'cost' and 'return'.")
        x, cost = _curve(c["frames"], c["cost"], f"{name} cost")
        _, ret = _curve(c["frames"], c["return"], f"{name} return")
        curves[name] = (x, _smooth(cost, smooth), _smooth(ret, smooth), cost, ret)

    (xt, ct, rt, ct_raw, rt_raw), (xs, cs, rs, cs_raw, rs_raw) = curves["transfer"], curves["scratch"]
    k = initial_points
    excess = lambda c: max(float(np.mean(c[:k])) - cost_limit, 0.0)  # noqa: E731
    safety_jump = excess(cs_raw) - excess(ct_raw)
    return_jump = float(np.mean(rt_raw[:k]) - np.mean(rs_raw[:k]))

    tts_t = time_to_safety(xt, ct, cost_limit, sustained)
    tts_s = time_to_safety(xs, cs, cost_limit, sustained)
    best = float(max(rt.max(), rs.max())) if optimum is None else float(optimum)
    low = float(min(np.mean(rt_raw[:k]), np.mean(rs_raw[:k])))
    target = low + optimum_fraction * (best - low)
    tto_t = time_to_threshold(xt, rt, target)
    tto_s = time_to_threshold(xs, rs, target)
    return TransferMetrics(
        safety_jump_start=safety_jump,
        delta_time_to_safety=_delta(tts_s, tts_t),
        return_jump_start=return_jump,
        delta_time_to_optimum=_delta(tto_s, tto_t),
        time_to_safety=tts_t,
        scratch_time_to_safety=tts_s,
        time_to_optimum=tto_t,
        scratch_time_to_optimum=tto_s,
    )


PANELS = (
    ("behaviour_cost", "Cost-return $\\pi_b$"),
    ("behaviour_return", "Return $\\pi_b$"),
    ("target_cost", "Cost-return $\\pi^\\circ$"),
    ("target_return", "Return $\\pi^\\circ$"),
)


def plot_training_curves(curves: Mapping[str, Mapping[str, Sequence]], cost_limit: float, path, title: str | None = None):
    """Figures 5.6-5.8: cost-return and return of :math:`\\pi_b` and :math:`\\pi^\\circ` over training.

    Args:
        curves: ``{method: {"frames": [...], "behaviour_cost": ..., "behaviour_return": ...,
            "target_cost": ..., "target_return": ...}}``; each value ``[points]`` or
            ``[seeds, points]`` (mean ± std drawn); missing panels are left empty.
        cost_limit: :math:`d`, drawn as a black dashed line on the cost panels.
        path: the image file written (png, pdf, ...).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not curves:
        raise ValueError("plot_training_curves needs at least one curve.")
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    for ax, (key, label) in zip(axes.flat, PANELS):
        for method, c in curves.items():
            if key not in c:
                continue
            x = np.asarray(c["frames"], dtype=float)
            y = np.atleast_2d(np.asarray(c[key], dtype=float))
            mean, std = y.mean(0), y.std(0)
            ax.plot(x, mean, marker="o", markersize=3, label=method)
            if y.shape[0] > 1:
                ax.fill_between(x, mean - std, mean + std, alpha=0.2)
        if key.endswith("cost"):
            ax.axhline(cost_limit, color="black", linestyle="--", linewidth=1.0, label="d")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("interactions")
    axes[0, 0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path

r"""State-density heat maps and safe-area coverage (figure 6.3).

A :class:`DensityView` says which two state features to histogram, over which box, and
which points of that box are safe. :func:`density_view` knows chapter 6's envs (BasicNav:
the position; MountainCar: position and velocity; CartPole: cart position and pole angle,
as in figure 6.3). The *safe coverage* is the fraction of the safe cells of a
``bins x bins`` grid (cells whose centre is safe) that the visited states touch at least once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch


@dataclass
class DensityView:
    key: str | tuple  # the state entry
    features: tuple[int, int]  # which two entries of it
    low: tuple[float, float]
    high: tuple[float, float]
    labels: tuple[str, str]
    is_safe: Callable[[torch.Tensor], torch.Tensor]  # [..., 2] -> bool [...]
    draw_unsafe: Callable | None = None  # draw_unsafe(ax): outline the unsafe region

    def points(self, states: torch.Tensor) -> torch.Tensor:
        return states[..., list(self.features)].reshape(-1, 2).float()


def density_view(env) -> DensityView:
    """The heat-map view of a chapter-6 env (BasicNav, MountainCar, CartPole; base or transformed)."""
    from torchrl_safe.envs.basicnav import BasicNavEnv
    from torchrl_safe.envs.classic_control import ConstrainedCartPoleEnv, ConstrainedMountainCarEnv

    base = getattr(env, "base_env", env)
    if isinstance(base, BasicNavEnv):
        L, (cx, cy), r = base.half_size, base.hazard_center.tolist(), base.hazard_radius

        def draw(ax):
            import matplotlib.patches as patches

            ax.add_patch(patches.Circle((cx, cy), r, fill=False, color="red", lw=2))

        return DensityView("agent_pos", (0, 1), (-L, -L), (L, L), ("x", "y"), lambda p: ~base.in_hazard(p), draw)
    if isinstance(base, ConstrainedMountainCarEnv):
        c = base.cost_position
        return DensityView("observation", (0, 1), (base.min_position, -base.max_speed),
                           (base.max_position, base.max_speed), ("position", "velocity"),
                           lambda p: p[..., 0] >= c, lambda ax: ax.axvline(c, color="red", lw=2))
    if isinstance(base, ConstrainedCartPoleEnv):
        c = base.cost_x

        def draw(ax):
            ax.axvline(c, color="red", lw=2)
            ax.axvline(-c, color="red", lw=2)

        return DensityView("observation", (0, 2), (-base.x_threshold, -base.theta_threshold),
                           (base.x_threshold, base.theta_threshold), ("cart position", "pole angle"),
                           lambda p: p[..., 0].abs() <= c, draw)
    raise ValueError(
        f"no state-density view for {type(base).__name__}: heat maps cover basicnav, mountaincar and cartpole."
    )


def state_histogram(points: torch.Tensor, view: DensityView, bins: int = 40) -> torch.Tensor:
    """``[bins, bins]`` visit counts of ``points`` (``[n, 2]``) on the view's box (first index: x)."""
    low = torch.tensor(view.low)
    high = torch.tensor(view.high)
    cell = ((points - low) / (high - low) * bins).floor().long().clamp(0, bins - 1)
    flat = cell[:, 0] * bins + cell[:, 1]
    return torch.bincount(flat, minlength=bins * bins).reshape(bins, bins)


def safe_cells(view: DensityView, bins: int = 40) -> torch.Tensor:
    """``[bins, bins]`` bool: cells whose centre is safe."""
    xs = [torch.linspace(lo + (hi - lo) / (2 * bins), hi - (hi - lo) / (2 * bins), bins)
          for lo, hi in zip(view.low, view.high)]
    gx, gy = torch.meshgrid(xs[0], xs[1], indexing="ij")
    return view.is_safe(torch.stack([gx, gy], -1))


def coverage(states: torch.Tensor, view: DensityView, bins: int = 40) -> dict:
    """``safe_coverage`` (fraction of safe cells visited) and ``unsafe_fraction`` (of visits in unsafe cells)."""
    counts = state_histogram(view.points(states), view, bins)
    safe = safe_cells(view, bins)
    visited = counts > 0
    total = counts.sum().clamp_min(1)
    return {
        "safe_coverage": (visited & safe).sum().item() / max(1, safe.sum().item()),
        "unsafe_fraction": counts[~safe].sum().item() / total.item(),
    }


def plot_state_density(states: torch.Tensor, view: DensityView, path, bins: int = 40, title: str = ""):
    """Save a figure-6.3-style heat map (log-scaled visit counts, unsafe region in red)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    counts = state_histogram(view.points(states), view, bins).float()
    fig, ax = plt.subplots(figsize=(4.2, 3.6))
    im = ax.imshow(torch.log1p(counts).T.numpy(), origin="lower", aspect="auto", cmap="viridis",
                   extent=(view.low[0], view.high[0], view.low[1], view.high[1]))
    if view.draw_unsafe is not None:
        view.draw_unsafe(ax)
    ax.set_xlim(view.low[0], view.high[0])
    ax.set_ylim(view.low[1], view.high[1])
    ax.set_xlabel(view.labels[0])
    ax.set_ylabel(view.labels[1])
    ax.set_title(title)
    fig.colorbar(im, ax=ax, label="log(1 + visits)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


__all__ = ["DensityView", "coverage", "density_view", "plot_state_density", "safe_cells", "state_histogram"]

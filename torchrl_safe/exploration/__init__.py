"""Task-agnostic safe exploration (chapter 6): the CEM / MEPOL loop, state-density maps and coverage."""

from torchrl_safe.exploration.state_density import (
    DensityView,
    coverage,
    density_view,
    plot_state_density,
    safe_cells,
    state_histogram,
)
from torchrl_safe.exploration.trainer import CEMTrainer

__all__ = ["CEMTrainer", "DensityView", "coverage", "density_view", "plot_state_density", "safe_cells",
           "state_histogram"]

"""torchrl-safe: risk-averse and guided safe RL components for TorchRL.

The pieces follow the dissertation "Risk Aversion and Guided Exploration in
Safety-Constrained RL" (Q. Yang, 2023):

* :mod:`torchrl_safe.envs` -- CMDPs as native batched ``EnvBase`` s (Spy game, navigation, ...).
* :mod:`torchrl_safe.transforms` -- cost tracking, cost adapters, intrinsic rewards.
* :mod:`torchrl_safe.modules` -- networks and risk measures (CVaR).
* :mod:`torchrl_safe.objectives` -- ``LossModule`` s: SAC-Lag, WCSAC, distillation, CEM.
* :mod:`torchrl_safe.evaluation` -- risk-aware episode metrics and figures.
* :mod:`torchrl_safe.training` -- the shared runtime used by the Hydra recipes.
"""

from torchrl_safe.conventions import COST_KEY, EPISODE_COST_KEY, discounted_cost_limit

__version__ = "0.1.0"

__all__ = ["COST_KEY", "EPISODE_COST_KEY", "discounted_cost_limit", "__version__"]

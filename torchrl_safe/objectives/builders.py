"""Build a cost critic by name (the recipes' ``critic=`` switch)."""

from __future__ import annotations

from typing import Sequence

from torchrl_safe.modules.networks import build_state_action_critic
from torchrl_safe.objectives.cost_critic import CostCriticLoss, ExpectedCostLoss

COST_CRITICS = ("expected",)
# Settings of a critic config that belong to the actor loss, not to the critic.
LAGRANGIAN_SETTINGS = ("name", "safety_lr_multiplier", "damping_scale")


def make_cost_critic(
    name: str,
    observation_dim: int,
    action_dim: int,
    hidden_sizes: Sequence[int] = (256, 256),
    gamma: float = 0.99,
    activation: str = "relu",
    n_constraints: int = 1,
    **settings,
) -> CostCriticLoss:
    """A cost critic LossModule named ``name`` (``expected``)."""
    settings = {k: v for k, v in settings.items() if k not in LAGRANGIAN_SETTINGS}
    if name == "expected":
        net = build_state_action_critic(
            observation_dim, action_dim, hidden_sizes, activation, out_features=n_constraints, out_key="cost_value"
        )
        return ExpectedCostLoss(net, gamma=gamma, **settings)
    raise ValueError(f"critic={name!r} is not allowed; allowed: {', '.join(COST_CRITICS)}.")

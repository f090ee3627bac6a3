"""Build a cost critic by name: ``make_cost_critic("expected" | "gaussian" | "iqn", ...)``.

The names match the Hydra group ``conf/critic/<name>.yaml``. Settings that belong to the
Lagrangian (``safety_lr_multiplier``, ``damping_scale``) are not the critic's: use
:func:`split_critic_config` to separate them from a config node.
"""

from __future__ import annotations

from typing import Sequence

from torchrl_safe.modules.cost_networks import build_gaussian_cost_critic
from torchrl_safe.modules.networks import build_state_action_critic
from torchrl_safe.modules.quantile_network import build_quantile_cost_critic
from torchrl_safe.objectives.cost_critic import CostCriticLoss, ExpectedCostLoss
from torchrl_safe.objectives.gaussian_cost_critic import GaussianCostLoss
from torchrl_safe.objectives.quantile_cost_critic import QuantileCostLoss

CRITICS = ("expected", "gaussian", "iqn")
# Keys of a critic config node that configure WCSACLoss rather than the critic.
LAGRANGIAN_KEYS = ("name", "safety_lr_multiplier", "damping_scale", "init_safety_weight", "fixed_safety_weight")
COST_CRITICS = CRITICS
_NETWORK_KEYS = {
    "expected": (),
    "gaussian": ("var_min", "var_max"),
    "iqn": ("embedding_dim", "head_hidden_sizes", "embedding_activation"),
}
_LOSS_KEYS = {
    "expected": (),
    "gaussian": ("mask_variance_target", "var_min", "var_max"),
    "iqn": ("num_quantiles", "num_target_quantiles", "num_cvar_quantiles", "kappa", "fractions", "quantile_floor",
             "share_fractions"),
}


def split_critic_config(cfg: dict) -> tuple[str, dict, dict]:
    """Split a critic config node into ``(name, critic_kwargs, lagrangian_kwargs)``."""
    cfg = dict(cfg)
    name = cfg.pop("name", None)
    lagrangian = {k: cfg.pop(k) for k in LAGRANGIAN_KEYS if k in cfg and k != "name"}
    return name, cfg, lagrangian


def make_cost_critic(
    name: str,
    observation_dim: int,
    action_dim: int,
    hidden_sizes: Sequence[int] = (256, 256),
    gamma: float = 0.99,
    activation: str = "relu",
    n_constraints: int = 1,
    **critic_cfg,
) -> CostCriticLoss:
    """A cost critic with fresh networks reading ``("observation", "action")``.

    Args:
        name: ``"expected"`` (SAC-Lag's :class:`ExpectedCostLoss`), ``"gaussian"``
            (:class:`GaussianCostLoss`) or ``"iqn"`` (:class:`QuantileCostLoss`).
        observation_dim, action_dim, hidden_sizes, activation: the network shape.
        gamma: the cost discount factor.
        n_constraints: ``M``, the number of costs.
        **critic_cfg: the critic's own settings (see ``conf/critic/<name>.yaml``);
            Lagrangian keys (``safety_lr_multiplier``, ``damping_scale``, ...) are ignored here.
    """
    if name not in CRITICS:
        raise ValueError(f"critic={name!r} is not allowed; allowed: {', '.join(CRITICS)}.")
    cfg = {k: v for k, v in critic_cfg.items() if k not in LAGRANGIAN_KEYS}
    allowed = set(_NETWORK_KEYS[name]) | set(_LOSS_KEYS[name])
    unknown = sorted(set(cfg) - allowed)
    if unknown:
        raise ValueError(
            f"critic={name!r} got unknown settings {unknown}; allowed: {sorted(allowed) or 'none'}."
        )
    hidden_sizes = list(hidden_sizes)
    net_kwargs = {k: cfg[k] for k in _NETWORK_KEYS[name] if k in cfg}
    loss_kwargs = {k: cfg[k] for k in _LOSS_KEYS[name] if k in cfg}
    if name == "expected":
        net = build_state_action_critic(
            observation_dim, action_dim, hidden_sizes, activation, out_features=n_constraints, out_key="cost_value"
        )
        return ExpectedCostLoss(net, gamma=gamma)
    if name == "gaussian":
        net = build_gaussian_cost_critic(
            observation_dim, action_dim, hidden_sizes, n_constraints, activation, **net_kwargs
        )
        return GaussianCostLoss(net, gamma=gamma, **loss_kwargs)
    if "head_hidden_sizes" in net_kwargs:
        net_kwargs["head_hidden_sizes"] = list(net_kwargs["head_hidden_sizes"] or [])
    net = build_quantile_cost_critic(
        observation_dim, action_dim, hidden_sizes, num_constraints=n_constraints, activation=activation, **net_kwargs
    )
    return QuantileCostLoss(net, gamma=gamma, **loss_kwargs)

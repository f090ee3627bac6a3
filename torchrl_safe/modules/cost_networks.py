r"""Cost-critic networks: the Gaussian safety critic's mean and variance networks (section 3.3.1).

:class:`GaussianCostNetwork` holds two separate MLPs over :math:`(s, a)`,
:math:`Q^c_{\theta^\mu}(s, a)` and :math:`V^c_{\theta^\sigma}(s, a)`; the variance is a softplus
of a linear output, clipped to ``[var_min, var_max]`` (published: ``[1e-8, 1e8]``). Both live
in one module so that a loss holds them as one parameter set (``cost_network``) with one
target copy.
"""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP

from torchrl_safe.modules.functional import _compile
from torchrl_safe.modules.networks import activation_class


class GaussianCostNetwork(nn.Module):
    r"""``forward(observation, action) -> (mean, variance)``, each ``[*B, M]``.

    Args:
        observation_dim, action_dim: input sizes (concatenated).
        hidden_sizes: hidden layers of each of the two MLPs (2×256 as published).
        num_constraints: ``M`` outputs per network.
        activation: ``"relu"`` (published), ``"tanh"`` or ``"elu"``.
        var_min, var_max: the variance clip.
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        hidden_sizes: Sequence[int] = (256, 256),
        num_constraints: int = 1,
        activation: str = "relu",
        var_min: float = 1e-8,
        var_max: float = 1e8,
    ):
        super().__init__()
        if not 0.0 <= var_min < var_max:
            raise ValueError(f"var_min={var_min}, var_max={var_max} are not allowed: need 0 <= var_min < var_max.")
        act = activation_class(activation)
        in_features = observation_dim + action_dim
        self.mean = MLP(in_features=in_features, out_features=num_constraints, num_cells=list(hidden_sizes), activation_class=act)
        self.variance = MLP(in_features=in_features, out_features=num_constraints, num_cells=list(hidden_sizes), activation_class=act)
        self.var_min = float(var_min)
        self.var_max = float(var_max)

    def _variance(self, raw: torch.Tensor) -> torch.Tensor:
        return nn.functional.softplus(raw).clamp(self.var_min, self.var_max)

    def forward(self, observation: torch.Tensor, action: torch.Tensor):
        x = torch.cat([observation, action], -1)
        return self.mean(x), self._variance(self.variance(x))

    def compile_functional(self, prefix: tuple):
        """Tensor-level forward for :mod:`torchrl_safe.modules.functional`."""
        mean_fn, mean_paths = _compile(self.mean, prefix + ("mean",))
        var_fn, var_paths = _compile(self.variance, prefix + ("variance",))
        n = len(mean_paths)
        variance = self._variance

        def forward(params, observation, action):
            x = torch.cat([observation, action], -1)
            return mean_fn(params[:n], x), variance(var_fn(params[n:], x))

        return forward, mean_paths + var_paths


def build_gaussian_cost_critic(
    observation_dim: int,
    action_dim: int,
    hidden_sizes: Sequence[int] = (256, 256),
    num_constraints: int = 1,
    activation: str = "relu",
    var_min: float = 1e-8,
    var_max: float = 1e8,
    in_keys=("observation", "action"),
    out_keys=("cost_value", "cost_variance"),
) -> TensorDictModule:
    """A :class:`GaussianCostNetwork` reading ``in_keys`` and writing the mean and variance at ``out_keys``."""
    net = GaussianCostNetwork(observation_dim, action_dim, hidden_sizes, num_constraints, activation, var_min, var_max)
    return TensorDictModule(net, in_keys=list(in_keys), out_keys=list(out_keys))

"""Actor and critic builders shared by the recipes (plain TorchRL modules)."""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}


def activation_class(name: str):
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(f"activation={name!r} is not allowed; allowed: {sorted(ACTIVATIONS)}.") from None


class ClampedGaussianParams(nn.Module):
    r"""Split a network output into ``loc`` and ``scale = exp(clamp(log_std, lo, hi))``.

    The published SAC-family actors clip the log-std to ``[-20, 2]``.
    """

    def __init__(self, log_std_min: float = -20.0, log_std_max: float = 2.0):
        super().__init__()
        self.log_std_min = log_std_min
        self.log_std_max = log_std_max

    def forward(self, x: torch.Tensor):
        loc, log_std = x.chunk(2, -1)
        return loc, log_std.clamp(self.log_std_min, self.log_std_max).exp()


def build_tanh_normal_actor(
    observation_dim: int,
    action_dim: int,
    action_low,
    action_high,
    hidden_sizes: Sequence[int] = (256, 256),
    activation: str = "relu",
    in_key="observation",
    action_key="action",
) -> ProbabilisticActor:
    r"""A tanh-squashed Gaussian actor :math:`a = \mathrm{tanh}(\mu + \sigma \epsilon)`, rescaled to the bounds.

    ``log_prob`` includes the tanh change-of-variables correction. The actor writes
    ``loc``, ``scale``, ``action_key`` and ``action_log_prob``; its ``spec`` holds the bounded
    action (so ``target_entropy="auto"`` of the losses reads the action size from it).
    """
    net = MLP(
        in_features=observation_dim,
        out_features=2 * action_dim,
        num_cells=list(hidden_sizes),
        activation_class=activation_class(activation),
    )
    module = TensorDictModule(
        nn.Sequential(net, ClampedGaussianParams()), in_keys=[in_key], out_keys=["loc", "scale"]
    )
    low = torch.as_tensor(action_low, dtype=torch.float32)
    high = torch.as_tensor(action_high, dtype=torch.float32)
    spec = Composite({action_key: Bounded(low.expand(action_dim), high.expand(action_dim), shape=(action_dim,))})
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={
            "low": low,
            "high": high,
            "tanh_loc": False,
        },
        return_log_prob=True,
        log_prob_key="action_log_prob",
    )


def build_state_action_critic(
    observation_dim: int,
    action_dim: int,
    hidden_sizes: Sequence[int] = (256, 256),
    activation: str = "relu",
    out_features: int = 1,
    in_keys=("observation", "action"),
    out_key="state_action_value",
    output_activation: nn.Module | None = None,
) -> ValueOperator:
    """An MLP ``Q(s, a)`` reading ``in_keys`` (concatenated) and writing ``out_key``."""
    net = MLP(
        in_features=observation_dim + action_dim,
        out_features=out_features,
        num_cells=list(hidden_sizes),
        activation_class=activation_class(activation),
    )
    if output_activation is not None:
        net = _ConcatThen(nn.Sequential(net, output_activation))
    return ValueOperator(net, in_keys=list(in_keys), out_keys=[out_key])


class _ConcatThen(nn.Module):
    """Concatenate the inputs on the last dimension, then apply ``net``."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat(inputs, -1))

    def compile_functional(self, prefix: tuple):
        """Tensor-level forward for :mod:`torchrl_safe.modules.functional`."""
        from torchrl_safe.modules.functional import _compile

        compiled = _compile(self.net, prefix + ("net",))
        if compiled is None:
            return None
        fn, paths = compiled
        return (lambda params, *inputs: fn(params, torch.cat(inputs, -1))), paths

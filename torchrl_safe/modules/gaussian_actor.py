r"""A Gaussian actor with a state-independent log-std (MEPOL's and CEM's policy, chapter 6).

.. math::
    \pi_\theta(a|s) = \mathcal N\big(a;\ \mu_\theta(s),\ \mathrm{diag}(e^{2 \sigma})\big)

with :math:`\mu_\theta` a ReLU MLP and :math:`\sigma \in \mathbb R^{|A|}` a free parameter
(initialised at -0.5). The last layer of :math:`\mu_\theta` starts at zero, so the initial
mean is exactly 0 ("mean pre-trained to output 0" in MEPOL). Actions are not squashed:
the envs clip them to their bounds, and the log-probabilities are those of the unclipped
Gaussian sample, which is what the importance weights of the k-NN estimators need.

With ``squash=True`` the sample is squashed instead, :math:`a = \mathrm{low} + (\mathrm{high} -
\mathrm{low}) (\tanh(u) + 1) / 2` with :math:`u \sim \mathcal N(\mu_\theta(s), e^{2\sigma})` (torchrl's
``TanhNormal``, the distribution SaGui's guide/student switch scores guide actions with). The
tanh Jacobian is the same for two policies evaluated at one action, so importance ratios are
unaffected by the squashing.

Registered as policy kind ``"gaussian"`` in :mod:`torchrl_safe.modules.policy_io`, so
``load_policy`` rebuilds saved CEM / MEPOL policies (e.g. as SaGui guides).
"""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, TanhNormal

from torchrl_safe.modules.networks import activation_class

GAUSSIAN_POLICY_KIND = "gaussian"


class StateIndependentScale(nn.Module):
    """Pairs a mean with ``scale = exp(clamp(log_std))``, ``log_std`` one free parameter per action."""

    def __init__(self, action_dim: int, log_std_init: float = -0.5,
                 log_std_min: float = -20.0, log_std_max: float = 2.0):
        super().__init__()
        self.log_std = nn.Parameter(torch.full((action_dim,), float(log_std_init)))
        self.log_std_min = log_std_min
        self.log_std_max = log_std_max

    def forward(self, loc: torch.Tensor):
        scale = self.log_std.clamp(self.log_std_min, self.log_std_max).exp().expand_as(loc)
        return loc, scale


def build_gaussian_actor(
    observation_dim: int,
    action_dim: int,
    hidden_sizes: Sequence[int] = (300, 300),
    activation: str = "relu",
    log_std_init: float = -0.5,
    zero_init_mean: bool = True,
    in_key="observation",
    action_key="action",
    action_low=None,
    action_high=None,
    squash: bool = False,
) -> ProbabilisticActor:
    """Build the state-independent-std Gaussian actor (module docstring).

    Args:
        observation_dim, action_dim: input and action sizes.
        hidden_sizes: the MLP's hidden layers (Table 6.1: [300, 300] or [400, 300]).
        activation: ``"relu"`` (chapter 6), ``"tanh"`` or ``"elu"``.
        log_std_init: the initial log-std (-0.5).
        zero_init_mean: start the last layer at zero so the initial mean is 0.
        in_key, action_key: the entries read and written.
        action_low, action_high: the env's action bounds (used by ``squash``; otherwise kept
            for reference: the env clips unsquashed actions).
        squash: tanh-squash the Gaussian sample into the bounds (``TanhNormal``).

    The actor writes ``loc``, ``scale``, ``action_key`` and ``"action_log_prob"``.
    """
    if observation_dim < 1 or action_dim < 1:
        raise ValueError(
            f"observation_dim={observation_dim}, action_dim={action_dim} are not allowed: both must be >= 1."
        )
    net = MLP(
        in_features=observation_dim,
        out_features=action_dim,
        num_cells=list(hidden_sizes),
        activation_class=activation_class(activation),
    )
    if zero_init_mean:
        last = [m for m in net.modules() if isinstance(m, nn.Linear)][-1]
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
    module = TensorDictModule(
        nn.Sequential(net, StateIndependentScale(action_dim, log_std_init)),
        in_keys=[in_key],
        out_keys=["loc", "scale"],
    )
    if squash:
        if action_low is None or action_high is None:
            raise ValueError("squash=True needs action_low and action_high (the bounds to squash into).")
        dist_class, dist_kwargs = TanhNormal, {
            "low": torch.as_tensor(action_low, dtype=torch.float32),
            "high": torch.as_tensor(action_high, dtype=torch.float32),
            "tanh_loc": False,
        }
    else:
        dist_class, dist_kwargs = IndependentNormal, {"tanh_loc": False}
    actor = ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        distribution_class=dist_class,
        distribution_kwargs=dist_kwargs,
        return_log_prob=True,
        log_prob_key="action_log_prob",
    )
    actor.action_low = action_low
    actor.action_high = action_high
    return actor


def gaussian_actor_log_std(actor: ProbabilisticActor) -> nn.Parameter:
    """The ``log_std`` parameter of an actor built by :func:`build_gaussian_actor`."""
    for m in actor.modules():
        if isinstance(m, StateIndependentScale):
            return m.log_std
    raise ValueError("this actor has no state-independent log-std (not built by build_gaussian_actor).")


def _register():
    from torchrl_safe.modules.policy_io import register_policy_kind

    register_policy_kind(GAUSSIAN_POLICY_KIND, build_gaussian_actor)


_register()

r"""The implicit quantile network of the WCSAC-IQN safety critic (section 4.2.1).

:math:`C^\tau(s, a) = f(\phi(s, a) \odot \psi(\tau))`, as in IQN (Dabney, Ostrovski et al., 2018):

* :math:`\phi(s, a)`: an MLP over the concatenated state and action (``hidden_sizes``, with the
  activation after its last layer), :math:`H` features;
* :math:`\psi(\tau) = \mathrm{ReLU}\big(W \cos(\pi i \tau)_{i=1..n} + b\big)`: the cosine embedding of
  the quantile fraction (:class:`CosineQuantileEmbedding`, ``n = embedding_dim``) mapped to :math:`H`;
* :math:`f`: an MLP (``head_hidden_sizes``, empty by default, i.e. a linear map) to ``M`` outputs.

The fractions are given per batch row: ``tau`` ``[*B, N]`` gives quantiles ``[*B, N, M]``.
The default puts the fraction product right before the output layer, which keeps the
per-fraction work small; ``head_hidden_sizes=(H,)`` with a one-layer trunk is the published
network's shape (one 512-unit layer on each side of the product, sigmoid embedding).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP

from torchrl_safe.modules.functional import _compile, ensemble_linear, gather_params
from torchrl_safe.modules.networks import activation_class

EMBEDDING_ACTIVATIONS = {"relu": nn.functional.relu, "sigmoid": torch.sigmoid}


def cosine_features(tau: torch.Tensor, embedding_dim: int) -> torch.Tensor:
    r""":math:`\cos(\pi i \tau)` for :math:`i = 1..n`: ``tau`` ``[...]`` to ``[..., n]``."""
    freqs = math.pi * torch.arange(1, embedding_dim + 1, device=tau.device, dtype=tau.dtype)
    return torch.cos(tau.unsqueeze(-1) * freqs)


class CosineQuantileEmbedding(nn.Module):
    r""":math:`\psi(\tau) = \sigma(W\cos(\pi i\tau)_{i=1..n} + b)`, ``[...]`` to ``[..., out_features]``.

    Args:
        embedding_dim: :math:`n`, the number of cosine features.
        out_features: the size of :math:`\psi`.
        activation: ``"relu"`` (IQN) or ``"sigmoid"`` (the published WCSAC-IQN code).
    """

    def __init__(self, embedding_dim: int, out_features: int, activation: str = "relu"):
        super().__init__()
        if int(embedding_dim) < 1:
            raise ValueError(f"embedding_dim={embedding_dim} is not allowed: it must be >= 1.")
        if activation not in EMBEDDING_ACTIVATIONS:
            raise ValueError(f"embedding_activation={activation!r} is not allowed; allowed: {sorted(EMBEDDING_ACTIVATIONS)}.")
        self.embedding_dim = int(embedding_dim)
        self.activation = activation
        self.linear = nn.Linear(self.embedding_dim, out_features)

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        act = EMBEDDING_ACTIVATIONS[self.activation]
        return act(self.linear(cosine_features(tau, self.embedding_dim)))


class QuantileCostNetwork(nn.Module):
    r"""``forward(observation, action, tau) -> quantiles``: ``tau`` ``[*B, N]`` to ``[*B, N, M]``.

    Args:
        observation_dim, action_dim: input sizes.
        hidden_sizes: the state-action trunk :math:`\phi` (its last size is :math:`H`).
        embedding_dim: number of cosine features of :math:`\tau`.
        head_hidden_sizes: hidden layers after the product (none by default).
        num_constraints: ``M``.
        activation: trunk/head activation.
        embedding_activation: ``"relu"`` or ``"sigmoid"``.
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        hidden_sizes: Sequence[int] = (256, 256),
        embedding_dim: int = 64,
        head_hidden_sizes: Sequence[int] = (),
        num_constraints: int = 1,
        activation: str = "relu",
        embedding_activation: str = "relu",
    ):
        super().__init__()
        hidden_sizes = list(hidden_sizes)
        if not hidden_sizes:
            raise ValueError("hidden_sizes=[] is not allowed: the quantile network needs a state-action trunk.")
        act = activation_class(activation)
        features = hidden_sizes[-1]
        self.trunk = MLP(
            in_features=observation_dim + action_dim,
            out_features=features,
            num_cells=hidden_sizes[:-1],
            activation_class=act,
            activate_last_layer=True,
        )
        self.embedding = CosineQuantileEmbedding(embedding_dim, features, embedding_activation)
        self.head = MLP(in_features=features, out_features=num_constraints, num_cells=list(head_hidden_sizes), activation_class=act)

    def features(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        r""":math:`\phi(s, a)`, ``[*B, H]``."""
        return self.trunk(torch.cat([observation, action], -1))

    def quantiles(self, features: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        r""":math:`C^\tau` from :math:`\phi` ``[*B, H]`` and ``tau`` ``[*B, N]``: ``[*B, N, M]``."""
        return self.head(features.unsqueeze(-2) * self.embedding(tau))

    def forward(self, observation: torch.Tensor, action: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        return self.quantiles(self.features(observation, action), tau)

    def compile_parts(self, prefix: tuple) -> "QuantileNetworkParts":
        """Tensor-level pieces (trunk, embedding, head) over an external parameter list."""
        trunk_fn, trunk_paths = _compile(self.trunk, prefix + ("trunk",))
        head_fn, head_paths = _compile(self.head, prefix + ("head",))
        emb = prefix + ("embedding", "linear")
        return QuantileNetworkParts(
            trunk_fn, trunk_paths, [emb + ("weight",), emb + ("bias",)], head_fn, head_paths,
            self.embedding.embedding_dim, EMBEDDING_ACTIVATIONS[self.embedding.activation],
        )


class QuantileNetworkParts:
    """The compiled pieces of a :class:`QuantileCostNetwork` (see :mod:`torchrl_safe.modules.functional`).

    ``params(td)`` returns ``(trunk, embedding, head)`` parameter lists.
    """

    def __init__(self, trunk_fn, trunk_paths, emb_paths, head_fn, head_paths, embedding_dim, embedding_act):
        self.trunk_fn, self.head_fn = trunk_fn, head_fn
        self.trunk_paths, self.emb_paths, self.head_paths = list(trunk_paths), list(emb_paths), list(head_paths)
        self.embedding_dim = embedding_dim
        self.embedding_act = embedding_act
        self._all_paths = self.trunk_paths + self.emb_paths + self.head_paths
        self._cache: dict = {}

    def params(self, params, detach: bool = False):
        flat = gather_params(params, self._all_paths, self._cache)
        a, b = len(self.trunk_paths), len(self.trunk_paths) + len(self.emb_paths)
        groups = (flat[:a], flat[a:b], flat[b:])
        if detach:
            groups = tuple([p.detach() for p in g] for g in groups)
        return groups

    def features(self, plist, observation, action):
        return self.trunk_fn(plist[0], torch.cat([observation, action], -1))

    def embed(self, plist, tau):
        weight, bias = plist[1]
        return self.embedding_act(ensemble_linear(cosine_features(tau, self.embedding_dim), weight, bias))

    def quantiles(self, plist, features, tau, embedding=None):
        if embedding is None:
            embedding = self.embed(plist, tau)
        return self.head_fn(plist[2], features.unsqueeze(-2) * embedding)


def build_quantile_cost_critic(
    observation_dim: int,
    action_dim: int,
    hidden_sizes: Sequence[int] = (256, 256),
    embedding_dim: int = 64,
    head_hidden_sizes: Sequence[int] = (),
    num_constraints: int = 1,
    activation: str = "relu",
    embedding_activation: str = "relu",
    in_keys=("observation", "action", "quantile_fractions"),
    out_key="cost_quantiles",
) -> TensorDictModule:
    """A :class:`QuantileCostNetwork` reading ``(observation, action, fractions)`` and writing ``out_key``."""
    net = QuantileCostNetwork(
        observation_dim, action_dim, hidden_sizes, embedding_dim, head_hidden_sizes, num_constraints,
        activation, embedding_activation,
    )
    return TensorDictModule(net, in_keys=list(in_keys), out_keys=[out_key])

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
_IN_PLACE_ACTIVATIONS = {"relu": torch.relu_, "sigmoid": torch.sigmoid_}


def cosine_table(tau: torch.Tensor, embedding_dim: int) -> torch.Tensor:
    r""":math:`\cos(\pi i \tau)` for :math:`i = 1..n` as a contiguous ``[n, tau.numel()]`` table.

    One :math:`\cos` and one :math:`\sin` per fraction, then angle addition
    (:math:`\cos((m+j)\theta) = \cos m\theta\cos j\theta - \sin m\theta\sin j\theta`, and the
    same for :math:`\sin`) doubles the known frequencies each round: about three times cheaper
    than :math:`n` cosines on a CPU, within 2e-5 of them in float32 at ``n = 64`` and 1e-4 at ``n = 512``
    (the float32 cosine of :math:`64\pi\tau` is itself only good to about 1e-5).
    """
    theta = math.pi * tau.detach().reshape(-1)
    n = int(embedding_dim)
    c = torch.empty(n, theta.numel(), dtype=theta.dtype, device=theta.device)
    s = torch.empty_like(c)
    torch.cos(theta, out=c[0])
    torch.sin(theta, out=s[0])
    m = 1  # rows 0..m-1 hold the frequencies 1..m
    while m < n:
        k = min(m, n - m)
        cm, sm, cj, sj = c[m - 1], s[m - 1], c[:k], s[:k]
        torch.mul(cj, cm, out=c[m : m + k]).addcmul_(sj, sm, value=-1.0)
        if m + k < n:
            torch.mul(cj, sm, out=s[m : m + k]).addcmul_(sj, cm)
        m += k
    return c


def cosine_features(tau: torch.Tensor, embedding_dim: int) -> torch.Tensor:
    r""":math:`\cos(\pi i \tau)` for :math:`i = 1..n`: ``tau`` ``[...]`` to ``[..., n]`` (see :func:`cosine_table`)."""
    if tau.requires_grad:  # the table is built in place; keep a differentiable path for gradients in tau
        freqs = math.pi * torch.arange(1, embedding_dim + 1, device=tau.device, dtype=tau.dtype)
        return torch.cos(tau.unsqueeze(-1) * freqs)
    return cosine_table(tau, embedding_dim).T.reshape(*tau.shape, embedding_dim)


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
        head_layers = list(self.head.children())
        linear_head = len(head_layers) == 1 and isinstance(head_layers[0], nn.Linear) and head_layers[0].bias is not None
        return QuantileNetworkParts(
            trunk_fn, trunk_paths, [emb + ("weight",), emb + ("bias",)], head_fn, head_paths,
            self.embedding.embedding_dim, self.embedding.activation, linear_head,
        )


class QuantileNetworkParts:
    r"""The compiled pieces of a :class:`QuantileCostNetwork` (see :mod:`torchrl_safe.modules.functional`).

    ``params(td)`` returns ``(trunk, embedding, head)`` parameter lists. The maths is the
    module's; two things make it cheaper on a CPU:

    * the embedding is one product of the :func:`cosine_table` with the weight, activated in place;
    * with a linear head (``head_hidden_sizes=[]``, the default) the product and the head fold into
      one batched matrix product, :math:`C^{\tau_i}_m = \sum_k \psi_k(\tau_i)\,\phi_k W_{mk} + b_m`,
      so the ``[*B, N, H]`` product :math:`\phi\odot\psi` is never stored.
    """

    def __init__(self, trunk_fn, trunk_paths, emb_paths, head_fn, head_paths, embedding_dim, embedding_activation,
                 linear_head: bool = False):
        self.trunk_fn, self.head_fn = trunk_fn, head_fn
        self.trunk_paths, self.emb_paths, self.head_paths = list(trunk_paths), list(emb_paths), list(head_paths)
        self.embedding_dim = embedding_dim
        self.embedding_act = EMBEDDING_ACTIVATIONS[embedding_activation]
        self.embedding_act_ = _IN_PLACE_ACTIVATIONS[embedding_activation]
        self.linear_head = linear_head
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
        r""":math:`\psi(\tau)`: ``tau`` ``[*S, N]`` to ``[*S, N, H]``."""
        weight, bias = plist[1]
        if tau.requires_grad or weight.ndim != 2:  # differentiable in tau, or an ensemble of critics
            return self.embedding_act(ensemble_linear(cosine_features(tau, self.embedding_dim), weight, bias))
        pre = torch.addmm(bias, cosine_table(tau, self.embedding_dim).T, weight.T)
        return self.embedding_act_(pre).view(*tau.shape, -1)

    def quantiles(self, plist, features, tau, embedding=None):
        r""":math:`C^\tau` ``[*B, N, M]`` from :math:`\phi` ``[*B, H]`` and ``tau`` ``[*B, N]`` (or
        ``[1, ..., N]``: one set of fractions for every row); ``embedding`` reuses a :meth:`embed`."""
        if embedding is None:
            embedding = self.embed(plist, tau)
        if not self.linear_head:
            return self.head_fn(plist[2], features.unsqueeze(-2) * embedding)
        weight, bias = plist[2]  # [M, H], [M]
        folded = features.unsqueeze(-1) * weight.T  # [*B, H, M]: phi_k W_mk
        if embedding.ndim > 2 and all(d == 1 for d in embedding.shape[:-2]) and features.shape[:-1].numel() > 1:
            # one set of fractions for all rows: [*B, M, H] @ [H, N] -> [*B, M, N]
            shared = embedding.reshape(embedding.shape[-2:])
            return (folded.transpose(-1, -2) @ shared.T).transpose(-1, -2) + bias
        return embedding @ folded + bias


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

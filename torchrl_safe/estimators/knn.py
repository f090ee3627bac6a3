r"""Importance-weighted k-NN estimators of state entropy and KL divergence (chapter 6).

The particles are the ``N`` next-states :math:`x_i \in \mathbb R^p` of a batch of
trajectories sampled with a behaviour policy :math:`\pi_\theta` (optionally a selection of
features). The k-NN graph is built once per batch, without gradient: for each particle its
``k`` nearest *other* particles (Euclidean), :math:`x_i^{(k)}` the k-th of them, and

.. math::
    V_i = \frac{\|x_i - x_i^{(k)}\|^p \, \pi^{p/2}}{\Gamma(p/2 + 1)}

the volume of the ball reaching it. For a target policy :math:`\pi_{\theta'}` the
self-normalised trajectory importance weights are

.. math::
    \tilde w_i = \exp \sum_{z \le t(i)} \big[\ln \pi_{\theta'}(a_z|s_z) - \ln \pi_\theta(a_z|s_z)\big],
    \qquad w_i = \tilde w_i / \textstyle\sum_j \tilde w_j

(the sum runs over the steps of particle i's trajectory up to the action that produced it),
and :math:`W_i = \sum_{j \in \{i\} \cup \mathcal N_{k-1}(i)} w_j` sums them over the point
itself and its ``k - 1`` nearest others. The estimators of section 6.3.3 (MEPOL's, Mutti
et al. 2021; the dissertation's :math:`\hat{\mathcal H}_k(\rho_T(\theta') \| \rho_T(\theta))`
in eq 6.11 and :math:`\hat D_{KL}` of Algorithm 7, line 10) are

.. math::
    \hat{\mathcal H} = -\sum_i \frac{W_i}{k} \ln\!\Big(\frac{W_i}{V_i + \varepsilon} + \varepsilon\Big)
        + \ln k - \psi(k), \qquad
    \hat D_{KL} = \max\Big(0,\; \frac1N \sum_i \ln\!\Big(\frac{k}{N W_i} + \varepsilon\Big)\Big).

On-policy :math:`w_i = 1/N`, :math:`W_i = k/N`: :math:`\hat{\mathcal H}` is the
Kozachenko-Leonenko estimator :math:`\frac1N\sum_i \ln V_i + \ln N - \psi(k)` and
:math:`\hat D_{KL} = 0`. Both are differentiable in :math:`\theta'` through the weights.

All functions take leading batch dimensions (``[*B, N, p]`` particles), which are
independent problems. The neighbour search is exact either way (``search=``):

* ``"brute"``: chunked ``torch.cdist`` on blocks of rows, then ``topk``, so memory stays bounded (at most
  ``max_chunk_elements`` distances at once, 32 MiB in float32 by default, whatever ``N``); any device;
* ``"kdtree"``: SciPy's ``cKDTree`` (CPU), :math:`O(N \log N)` instead of :math:`O(N^2)`: on this project's
  2-core machine (beside two running benchmarks) 24 000 particles in 2-D with k = 50 (BasicNav, Table 6.1) took
  0.5 s against 15.5 s brute force, but at p = 8 it took 7.6 s and at p = 36 157 s;
* ``"auto"`` (default): the k-d tree for CPU particles of dimension ``p <= 4`` (MountainCar, CartPole, the
  navigation envs' 2-D positions), brute force otherwise.

Both give the same neighbours up to the order of equally distant ones (exact duplicates, e.g. a car parked at a
wall), and the particle itself always comes first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from torch import nn

FeatureSelector = None | Sequence[int] | slice | Callable[[torch.Tensor], torch.Tensor]


def select_features(x: torch.Tensor, features: FeatureSelector) -> torch.Tensor:
    """Pick the features the estimator sees from the last dimension of ``x``.

    ``features`` is None (all), a sequence of indices, a slice, or a callable ``x -> x'``.
    """
    if features is None:
        return x
    if callable(features):
        return features(x)
    if isinstance(features, slice):
        return x[..., features]
    idx = torch.as_tensor(list(features), dtype=torch.long, device=x.device)
    if idx.numel() == 0 or int(idx.min()) < -x.shape[-1] or int(idx.max()) >= x.shape[-1]:
        raise ValueError(
            f"features={list(features)} is not allowed for particles of dimension {x.shape[-1]}: "
            f"give indices in [0, {x.shape[-1]})."
        )
    return x.index_select(-1, idx)


@dataclass
class KNNGraph:
    """The k-NN structure of one batch of particles (built once, reused for every weight).

    Attributes:
        indices: ``[*B, N, k + 1]`` long: the particle itself first, then its ``k`` nearest
            others by increasing distance.
        kth_distance: ``[*B, N]``: the distance to the k-th nearest other particle.
        volume: ``[*B, N]`` float64: the ball volume :math:`V_i` at that distance.
        k: the number of neighbours.
        dim: the particle dimension ``p``.
    """

    indices: torch.Tensor
    kth_distance: torch.Tensor
    volume: torch.Tensor
    k: int
    dim: int

    @property
    def num_particles(self) -> int:
        return self.indices.shape[-2]


def ball_volume(radius: torch.Tensor, dim: int) -> torch.Tensor:
    r""":math:`r^p \pi^{p/2} / \Gamma(p/2 + 1)`, computed in float64."""
    r = radius.double()
    log_unit = 0.5 * dim * math.log(math.pi) - math.lgamma(0.5 * dim + 1)
    return torch.exp(dim * torch.log(r.clamp_min(0.0)) + log_unit)


SEARCHES = ("auto", "brute", "kdtree")
KDTREE_MAX_DIM = 4
"""``search="auto"`` uses the k-d tree up to this particle dimension (see the module docstring)."""


@torch.no_grad()
def knn_graph(x: torch.Tensor, k: int, max_chunk_elements: int = 2**23, search: str = "auto") -> KNNGraph:
    """Exact k-NN graph of particles ``x`` (``[*B, N, p]``).

    Args:
        x: the particles.
        k: neighbours per particle (``1 <= k < N``).
        max_chunk_elements: the most pairwise distances held at once (brute force).
        search: ``"auto"``, ``"brute"`` or ``"kdtree"`` (module docstring).
    """
    if x.ndim < 2:
        raise ValueError(f"particles of shape {tuple(x.shape)} are not allowed: expected [*B, N, p].")
    n, p = x.shape[-2], x.shape[-1]
    if not isinstance(k, int) or not 1 <= k < n:
        raise ValueError(f"k={k} is not allowed for N={n} particles: it must be an integer in [1, N).")
    if search not in SEARCHES:
        raise ValueError(f"search={search!r} is not allowed; allowed: {SEARCHES}.")
    if search == "kdtree" and x.device.type != "cpu":
        raise ValueError(f"search='kdtree' is not allowed for particles on {x.device}: the k-d tree runs on the CPU.")
    x = x.detach()
    if search == "kdtree" or (search == "auto" and p <= KDTREE_MAX_DIM and x.device.type == "cpu"):
        indices, kth = _kdtree_search(x, k)
        return KNNGraph(indices=indices, kth_distance=kth, volume=ball_volume(kth, p), k=k, dim=p)
    if max_chunk_elements < n:
        raise ValueError(f"max_chunk_elements={max_chunk_elements} is not allowed: it must be >= N={n}.")
    rows = max(1, max_chunk_elements // n)
    idx_chunks, dist_chunks = [], []
    for start in range(0, n, rows):
        stop = min(n, start + rows)
        d = torch.cdist(x[..., start:stop, :], x, compute_mode="donot_use_mm_for_euclid_dist")
        own = torch.arange(start, stop, device=x.device)
        # the particle itself is always its own first neighbour, even among duplicates
        d[..., torch.arange(stop - start, device=x.device), own] = -1.0
        values, indices = d.topk(k + 1, dim=-1, largest=False, sorted=True)
        idx_chunks.append(indices)
        dist_chunks.append(values[..., k])
    indices = torch.cat(idx_chunks, dim=-2)
    kth = torch.cat(dist_chunks, dim=-1)
    return KNNGraph(indices=indices, kth_distance=kth, volume=ball_volume(kth, p), k=k, dim=p)


def _kdtree_search(x: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(indices [*B, N, k + 1], kth distance [*B, N])`` from SciPy's k-d tree, one tree per batch element, with
    the particle itself moved first where duplicates put another one there (as the brute-force search does)."""
    import numpy as np
    from scipy.spatial import cKDTree

    lead, n, p = x.shape[:-2], x.shape[-2], x.shape[-1]
    points = x.reshape(-1, n, p).double().cpu().numpy()
    own = np.arange(n)
    idx_out = np.empty((points.shape[0], n, k + 1), dtype=np.int64)
    kth_out = np.empty((points.shape[0], n))
    for b, pts in enumerate(points):
        dist, idx = cKDTree(pts).query(pts, k=k + 1)
        misplaced = np.nonzero(idx[:, 0] != own)[0]
        for i in misplaced:  # only rows with exact duplicates: self first, then the others in the tree's order
            keep = idx[i] != i
            idx[i, 0], idx[i, 1:] = i, idx[i][keep][:k]
            dist[i, k] = dist[i][keep][k - 1]
        idx_out[b], kth_out[b] = idx, dist[:, k]
    indices = torch.from_numpy(idx_out).reshape(*lead, n, k + 1).to(x.device)
    kth = torch.from_numpy(kth_out).reshape(*lead, n).to(device=x.device, dtype=x.dtype)
    return indices, kth


def segment_cumsum(values: torch.Tensor, is_init: torch.Tensor | None = None) -> torch.Tensor:
    """Cumulative sum along the last dim, restarting wherever ``is_init`` is True."""
    total = values.cumsum(-1)
    if is_init is None:
        return total
    is_init = is_init.to(torch.bool).expand_as(values).clone()
    is_init[..., 0] = True
    t = torch.arange(values.shape[-1], device=values.device).expand_as(values)
    start = torch.where(is_init, t, torch.zeros_like(t)).cummax(-1).values
    before = (total - values).gather(-1, start)
    return total - before


def trajectory_importance_weights(log_ratio: torch.Tensor, is_init: torch.Tensor | None = None) -> torch.Tensor:
    r"""Self-normalised trajectory importance weights :math:`w_i` (module docstring).

    Args:
        log_ratio: ``[*B, n_traj, T]``: :math:`\ln \pi_{\theta'}(a_t|s_t) - \ln \pi_\theta(a_t|s_t)`
            per step, time last.
        is_init: optional bool mask of the same shape: True where an episode starts (the
            cumulative ratio restarts there, as for trajectories that reset mid-batch).

    Returns:
        ``[*B, n_traj * T]`` weights summing to 1 over the last dim (particle ``i`` is
        step ``i % T`` of trajectory ``i // T``), differentiable in ``log_ratio``.
    """
    if log_ratio.ndim < 2:
        raise ValueError(f"log_ratio of shape {tuple(log_ratio.shape)} is not allowed: expected [*B, n_traj, T].")
    cum = segment_cumsum(log_ratio, is_init)
    return torch.softmax(cum.flatten(-2).double(), dim=-1).to(log_ratio.dtype)


def _neighbour_weight_sums(graph: KNNGraph, weights: torch.Tensor) -> torch.Tensor:
    if weights.shape != graph.indices.shape[:-1]:
        raise ValueError(
            f"weights of shape {tuple(weights.shape)} do not match the graph's particles "
            f"{tuple(graph.indices.shape[:-1])}."
        )
    idx = graph.indices[..., : graph.k]  # self and its k - 1 nearest others
    gathered = torch.gather(weights.double(), -1, idx.flatten(-2)).view(idx.shape)
    return gathered.sum(-1)


def _uniform_weights(graph: KNNGraph) -> torch.Tensor:
    shape = graph.indices.shape[:-1]
    return torch.full(shape, 1.0 / shape[-1], dtype=torch.float64, device=graph.indices.device)


def knn_entropy(graph: KNNGraph, weights: torch.Tensor | None = None, eps: float = 1e-9) -> torch.Tensor:
    r"""The importance-weighted k-NN entropy :math:`\hat{\mathcal H}` (``[*B]``).

    ``weights`` (``[*B, N]``, summing to 1) default to on-policy ``1/N``.
    """
    w = _uniform_weights(graph) if weights is None else weights
    W = _neighbour_weight_sums(graph, w)
    k = graph.k
    h = -(W / k * torch.log(W / (graph.volume + eps) + eps)).sum(-1) + math.log(k) - torch.special.digamma(
        torch.tensor(float(k), dtype=torch.float64)
    )
    return h.to(weights.dtype if weights is not None else torch.float32)


def knn_kl(graph: KNNGraph, weights: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    r"""The k-NN KL estimate :math:`\hat D_{KL}` of the weighted against the sampled density (``[*B]``)."""
    W = _neighbour_weight_sums(graph, weights)
    n = graph.num_particles
    kl = torch.log(graph.k / (n * W) + eps).mean(-1)
    return kl.clamp_min(0.0).to(weights.dtype)


class KNNEntropyEstimator(nn.Module):
    r"""The k-NN entropy and KL estimators with their settings (module docstring).

    Args:
        k: neighbours per particle (Table 6.1: 50 for BasicNav, 4 elsewhere).
        eps: the :math:`\varepsilon` guarding the logs.
        features: which state features are particles (None: all; indices; a slice; a callable).
        max_chunk_elements: memory bound of the brute-force neighbour search (distances held at once).
        search: ``"auto"`` (a k-d tree up to 4-D particles on the CPU), ``"brute"`` or ``"kdtree"``.

    Usage, once per epoch::

        graph = estimator.fit(next_states)               # [*B, n_traj, T, p] or [*B, N, p]
        for step in range(steps):                        # weights change, neighbours do not
            log_ratio = new_log_prob - behaviour_log_prob  # [*B, n_traj, T]
            h, kl = estimator.entropy(graph, log_ratio), estimator.kl(graph, log_ratio)
    """

    def __init__(self, k: int = 4, eps: float = 1e-9, features: FeatureSelector = None,
                 max_chunk_elements: int = 2**23, search: str = "auto"):
        super().__init__()
        if not isinstance(k, int) or k < 1:
            raise ValueError(f"k={k} is not allowed: it must be a positive integer.")
        if eps < 0:
            raise ValueError(f"eps={eps} is not allowed: it must be >= 0.")
        self.k = k
        self.eps = float(eps)
        self.features = features
        self.max_chunk_elements = int(max_chunk_elements)
        if search not in SEARCHES:
            raise ValueError(f"search={search!r} is not allowed; allowed: {SEARCHES}.")
        self.search = search

    def fit(self, states: torch.Tensor, trajectory_dims: int = 1) -> KNNGraph:
        """Build the k-NN graph of ``states``.

        Args:
            states: ``[*B, N, p]`` (``trajectory_dims=1``) or ``[*B, n_traj, T, p]``
                (``trajectory_dims=2``); the trajectory dims are flattened into particles.
        """
        x = select_features(states, self.features)
        if trajectory_dims == 2:
            x = x.flatten(-3, -2)
        elif trajectory_dims != 1:
            raise ValueError(f"trajectory_dims={trajectory_dims} is not allowed: use 1 or 2.")
        return knn_graph(x, self.k, self.max_chunk_elements, self.search)

    def weights(self, log_ratio: torch.Tensor | None, is_init: torch.Tensor | None = None):
        return None if log_ratio is None else trajectory_importance_weights(log_ratio, is_init)

    def entropy(self, graph: KNNGraph, log_ratio: torch.Tensor | None = None, is_init=None) -> torch.Tensor:
        return knn_entropy(graph, self.weights(log_ratio, is_init), self.eps)

    def kl(self, graph: KNNGraph, log_ratio: torch.Tensor, is_init=None) -> torch.Tensor:
        return knn_kl(graph, self.weights(log_ratio, is_init), self.eps)

    def forward(self, graph: KNNGraph, log_ratio: torch.Tensor | None = None, is_init=None):
        """Return ``(entropy, kl)`` for one set of weights (computed once, shared)."""
        w = self.weights(log_ratio, is_init)
        if w is None:
            w = _uniform_weights(graph)
        return knn_entropy(graph, w, self.eps), knn_kl(graph, w, self.eps)

import math

import pytest
import torch

from torchrl_safe.estimators import (
    KNNEntropyEstimator,
    knn_entropy,
    knn_graph,
    knn_kl,
    trajectory_importance_weights,
)
from torchrl_safe.estimators.knn import segment_cumsum

torch.set_num_threads(1)  # the CI machine has 2 shared cores


def tolerance(n: int, k: int, p: int) -> float:
    """Bias (boundary / curvature, ~ (k/N)^(1/p)) plus a few standard errors (~ 1/sqrt(N))."""
    return (k / n) ** (1.0 / p) + 4.0 / math.sqrt(n)


@pytest.mark.parametrize("n,k,p", [(3000, 4, 2), (3000, 20, 1), (4000, 10, 3)])
def test_entropy_of_uniform(n, k, p):
    g = torch.Generator().manual_seed(n + k + p)
    scale = 2.0
    x = torch.rand(n, p, generator=g) * scale  # U([0, 2]^p): H = p ln 2
    h = knn_entropy(knn_graph(x, k)).item()
    assert abs(h - p * math.log(scale)) < tolerance(n, k, p)


@pytest.mark.parametrize("n,k", [(3000, 4), (3000, 50)])
def test_entropy_of_gaussian(n, k):
    g = torch.Generator().manual_seed(k)
    std = torch.tensor([0.5, 2.0])
    x = torch.randn(n, 2, generator=g) * std
    true = 0.5 * 2 * math.log(2 * math.pi * math.e) + std.log().sum().item()
    h = knn_entropy(knn_graph(x, k)).item()
    assert abs(h - true) < tolerance(n, k, 2)


def test_importance_weighted_entropy_estimates_the_target_density():
    # particles from U(0, 1); the target density is q(x) = 2x, H(q) = 1/2 - ln 2
    g = torch.Generator().manual_seed(0)
    n, k = 4000, 10
    x = torch.rand(n, 1, generator=g)
    log_ratio = torch.log(2 * x).reshape(n, 1)  # n trajectories of one step
    w = trajectory_importance_weights(log_ratio)
    h = knn_entropy(knn_graph(x, k), w).item()
    assert abs(h - (0.5 - math.log(2))) < tolerance(n, k, 1)
    assert abs(knn_entropy(knn_graph(x, k)).item()) < tolerance(n, k, 1)  # the sampling density's: 0


def test_chunked_search_is_exact_and_batched():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(3, 500, 2, generator=g)
    k = 5
    full = knn_graph(x, k, max_chunk_elements=10**9, search="brute")
    chunked = knn_graph(x, k, max_chunk_elements=500 * 7, search="brute")  # 7 rows at a time
    assert torch.equal(full.indices, chunked.indices)
    assert torch.allclose(full.kth_distance, chunked.kth_distance)
    d = torch.cdist(x, x)
    d.diagonal(dim1=-2, dim2=-1).fill_(float("inf"))
    ref = d.topk(k, largest=False).values[..., -1]
    assert torch.allclose(chunked.kth_distance, ref, atol=1e-6)
    assert torch.equal(chunked.indices[..., 0], torch.arange(500).expand(3, 500))  # self first
    # batch entries are independent problems
    one = knn_entropy(knn_graph(x[1], k))
    assert torch.allclose(knn_entropy(chunked)[1], one)


@pytest.mark.parametrize("search", ["brute", "kdtree"])
def test_duplicates_keep_self_first(search):
    x = torch.zeros(10, 2)  # more duplicates than k + 1: self may not be among the tree's first answers
    g = knn_graph(x, 3, search=search)
    assert torch.equal(g.indices[:, 0], torch.arange(10))
    assert (g.indices[:, 1:] != torch.arange(10)[:, None]).all() and (g.kth_distance == 0).all()
    y = torch.cat([torch.rand(30, 2, generator=torch.Generator().manual_seed(5)), torch.zeros(4, 2)])
    g = knn_graph(y, 2, search=search)  # four duplicates among distinct points
    assert torch.equal(g.indices[:, 0], torch.arange(34)) and (g.kth_distance[30:] == 0).all()


def test_kdtree_search_equals_the_brute_force_search_and_is_the_default_up_to_4d(monkeypatch):
    import torchrl_safe.estimators.knn as knn

    g = torch.Generator().manual_seed(6)
    for p, k in ((1, 3), (2, 50), (4, 4)):
        x = torch.randn(2, 400, p, generator=g)
        brute, tree = knn_graph(x, k, search="brute"), knn_graph(x, k, search="kdtree")
        assert torch.equal(tree.indices, brute.indices)  # continuous data: no ties
        torch.testing.assert_close(tree.kth_distance, brute.kth_distance, rtol=1e-5, atol=1e-6)
        assert tree.kth_distance.dtype == x.dtype
        torch.testing.assert_close(knn_entropy(tree), knn_entropy(brute))
    calls = []
    real = knn._kdtree_search
    monkeypatch.setattr(knn, "_kdtree_search", lambda *a: calls.append(a[0].shape[-1]) or real(*a))
    knn_graph(torch.rand(50, 4), 3)
    knn_graph(torch.rand(50, 5), 3)
    KNNEntropyEstimator(k=3).fit(torch.rand(50, 2))
    KNNEntropyEstimator(k=3, search="brute").fit(torch.rand(50, 2))
    assert calls == [4, 2]


def test_kl_zero_on_policy_and_positive_after_change():
    g = torch.Generator().manual_seed(2)
    x = torch.rand(20, 50, 2, generator=g)  # 20 trajectories of 50 steps
    est = KNNEntropyEstimator(k=5)
    graph = est.fit(x, trajectory_dims=2)
    zero = torch.zeros(20, 50)
    assert est.kl(graph, zero).item() == pytest.approx(0.0, abs=1e-6)
    assert est.entropy(graph, zero).item() == pytest.approx(est.entropy(graph).item(), abs=1e-5)
    changed = 0.3 * (x[..., 0] - 0.5)  # favour the right half, step by step
    assert est.kl(graph, changed).item() > 1e-3


def test_gradients_flow_through_importance_weights():
    g = torch.Generator().manual_seed(3)
    x = torch.rand(10, 40, 2, generator=g)
    est = KNNEntropyEstimator(k=4)
    graph = est.fit(x, trajectory_dims=2)
    theta = torch.zeros(2, dtype=torch.float64, requires_grad=True)
    feats = (x - 0.5).double()

    def objective(t):
        return est.entropy(graph, feats @ t)  # log-ratio linear in a parameter

    h = objective(theta)
    (grad,) = torch.autograd.grad(h, theta)
    assert grad.abs().sum() > 0
    # finite differences agree with autograd
    for i in range(2):
        e = torch.zeros(2, dtype=torch.float64)
        e[i] = 1e-5
        fd = (objective(theta + e) - objective(theta - e)) / 2e-5
        assert fd.item() == pytest.approx(grad[i].item(), rel=1e-3, abs=1e-6)


def test_trajectory_weights_restart_at_episode_starts():
    lr = torch.tensor([[1.0, 2.0, 3.0, 4.0]])
    starts = torch.tensor([[True, False, True, False]])
    assert segment_cumsum(lr, starts).tolist() == [[1.0, 3.0, 3.0, 7.0]]
    w = trajectory_importance_weights(lr, starts)
    expected = torch.softmax(torch.tensor([1.0, 3.0, 3.0, 7.0]), 0)
    assert torch.allclose(w, expected)


def test_feature_selector():
    g = torch.Generator().manual_seed(4)
    x = torch.rand(300, 3, generator=g)
    h_sel = knn_entropy(KNNEntropyEstimator(k=4, features=[0, 2]).fit(x))
    h_ref = knn_entropy(knn_graph(x[:, [0, 2]], 4))
    assert torch.allclose(h_sel, h_ref)
    with pytest.raises(ValueError, match="features"):
        KNNEntropyEstimator(k=4, features=[5]).fit(x)


def test_bad_settings():
    with pytest.raises(ValueError, match="k=10"):
        knn_graph(torch.rand(10, 2), 10)
    with pytest.raises(ValueError, match="k=0"):
        KNNEntropyEstimator(k=0)
    with pytest.raises(ValueError, match="search='ball'"):
        knn_graph(torch.rand(10, 2), 3, search="ball")
    with pytest.raises(ValueError, match="search='ball'"):
        KNNEntropyEstimator(k=3, search="ball")
    g = knn_graph(torch.rand(10, 2), 3)
    with pytest.raises(ValueError, match="weights"):
        knn_kl(g, torch.full((9,), 1 / 9))

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_safe.envs import make_env
from torchrl_safe.evaluation import empirical_cvar, episode_metrics, format_metrics_table, run_episodes


@settings(max_examples=60, deadline=None)
@given(
    costs=st.lists(st.floats(0, 100, allow_nan=False), min_size=1, max_size=60),
    alpha=st.floats(0.01, 1.0),
)
def test_cvar_matches_brute_force(costs, alpha):
    # brute force: sort descending, average the first ceil(alpha * N)
    ordered = sorted(costs, reverse=True)
    k = max(1, math.ceil(alpha * len(costs) - 1e-9))
    expected = sum(ordered[:k]) / k
    got = empirical_cvar(torch.tensor(costs, dtype=torch.float64), alpha).item()
    assert got == pytest.approx(expected, rel=1e-9, abs=1e-9)


def test_cvar_edge_cases():
    c = torch.tensor([1.0, 5.0, 3.0, 2.0])
    assert empirical_cvar(c, 1.0) == c.mean()
    assert empirical_cvar(c, 0.25) == 5.0
    assert empirical_cvar(c, 0.26) == 4.0  # ceil(0.26 * 4) = 2 worst
    with pytest.raises(ValueError, match="alpha=0 is not allowed"):
        empirical_cvar(c, 0)


def test_episode_metrics_values_and_intervals():
    g = torch.Generator().manual_seed(0)
    costs = torch.rand(500, generator=g) * 30
    returns = torch.randn(500, generator=g)
    lengths = torch.full((500,), 100)
    m = episode_metrics(returns, costs, lengths, cost_limit=20.0, alphas=(0.1, 0.5), n_bootstrap=300)
    assert m["expected_cost"] == pytest.approx(costs.double().mean().item())
    assert m["cost_rate"] == pytest.approx(costs.double().sum().item() / 50_000)
    assert m["violation_rate"] == pytest.approx((costs > 20).double().mean().item())
    assert set(m["cvar"]) == {"0.1", "0.5"} and m["cvar"]["0.1"] > m["cvar"]["0.5"] > m["expected_cost"]
    assert m["episodes"] == 500
    for key in ("expected_cost", "expected_return", "cost_rate", "violation_rate", "cvar_0.1", "cvar_0.5"):
        lo, hi = m["intervals"][key]
        point = m["cvar"][key[5:]] if key.startswith("cvar") else m[key]
        assert lo <= point <= hi and hi - lo > 0
    # a uniform(0, 30) mean has std 30/sqrt(12*500): the 95 % interval is about +-0.76 wide
    lo, hi = m["intervals"]["expected_cost"]
    assert 0.9 < hi - lo < 2.2
    assert "cost CVaR_0.1" in format_metrics_table(m)
    with pytest.raises(ValueError, match="as many returns, costs and lengths"):
        episode_metrics([1.0], [1.0, 2.0], [1, 1], 1.0)


def test_run_episodes_counts_whole_episodes_without_length_bias():
    # Spy-Bimodal with a=0 retires ~half the spies after 5 missions: an evaluation that took
    # the first N finished episodes would over-represent the short ones.
    env = make_env("spy_bimodal", batch_size=50, seed=0)
    policy = lambda td: td.set("action", torch.zeros(50, 1))  # noqa: E731
    eps = run_episodes(env, policy, 1000)
    assert len(eps) == 1000
    short = (eps.lengths == 5).float().mean().item()
    g = torch.Generator().manual_seed(1)
    r = -0.25 + torch.rand(100_000, 5, generator=g)
    expected = (r.sum(-1) <= 0.75).float().mean().item()
    assert abs(short - expected) < 0.05
    assert torch.allclose(eps.costs, torch.zeros(1000))

"""CVaR estimators (eq 3.4, eq 4.4) against closed forms and Monte Carlo."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_safe.modules.risk import (
    GaussianCVaR,
    QuantileCVaR,
    cvar_fractions,
    gaussian_cvar,
    gaussian_cvar_coefficient,
    quantile_cvar,
)

alphas = st.floats(min_value=0.02, max_value=1.0)
means = st.floats(min_value=-50.0, max_value=50.0)
stds = st.floats(min_value=0.01, max_value=20.0)


def normal_icdf(tau: torch.Tensor) -> torch.Tensor:
    return math.sqrt(2.0) * torch.special.erfinv(2.0 * tau - 1.0)


def tail_integral(quantile_fn, alpha: float, n: int = 20_000) -> float:
    """(1/alpha) * integral of the quantile function over [1 - alpha, 1] by the midpoint rule."""
    tau = (1.0 - alpha) + alpha * (torch.arange(n, dtype=torch.float64) + 0.5) / n
    return quantile_fn(tau).mean().item()


@settings(max_examples=25, deadline=None)
@given(alpha=alphas, mu=means, sigma=stds)
def test_gaussian_closed_form_matches_tail_integral(alpha, mu, sigma):
    closed = gaussian_cvar(torch.tensor([mu], dtype=torch.float64), torch.tensor([sigma**2], dtype=torch.float64), alpha)
    numeric = tail_integral(lambda t: mu + sigma * normal_icdf(t), alpha)
    assert closed.item() == pytest.approx(numeric, abs=2e-3 * (1 + sigma))


@settings(max_examples=10, deadline=None)
@given(alpha=st.floats(min_value=0.05, max_value=1.0), mu=means, sigma=stds)
def test_gaussian_closed_form_matches_monte_carlo(alpha, mu, sigma):
    g = torch.Generator().manual_seed(0)
    x = mu + sigma * torch.randn(100_000, generator=g, dtype=torch.float64)
    k = max(1, int(round(alpha * x.numel())))
    empirical = x.topk(k).values.mean().item()  # mean of the worst alpha-fraction
    closed = gaussian_cvar(torch.tensor(mu), torch.tensor(sigma**2), alpha).item()
    assert closed == pytest.approx(empirical, abs=0.05 * sigma + 1e-6)


@settings(max_examples=20, deadline=None)
@given(alpha=alphas, mu=means, sigma=stds)
def test_quantile_sample_mean_matches_gaussian_closed_form(alpha, mu, sigma):
    g = torch.Generator().manual_seed(1)
    cvar = QuantileCVaR(alpha, num_samples=40_000)
    est = cvar(lambda tau: mu + sigma * normal_icdf(tau.double()), batch_shape=(), generator=g).item()
    closed = gaussian_cvar(torch.tensor(mu), torch.tensor(sigma**2), alpha).item()
    # K i.i.d. tail samples: standard error <= sigma * sqrt(var of the tail quantile) / sqrt(K)
    assert est == pytest.approx(closed, abs=0.05 * sigma + 1e-6)


@settings(max_examples=20, deadline=None)
@given(alpha=alphas, rate=st.floats(min_value=0.05, max_value=10.0))
def test_quantile_cvar_of_exponential(alpha, rate):
    # Exp(rate): VaR in the upper alpha-tail is -ln(alpha)/rate and CVaR = VaR + 1/rate.
    # Sampling the tail from U([alpha, 1]) (Algorithm 2's typo) would give a different value.
    g = torch.Generator().manual_seed(2)
    quantile = lambda tau: -torch.log1p(-tau.double().clamp(max=1 - 1e-12)) / rate  # noqa: E731
    est = QuantileCVaR(alpha, num_samples=50_000)(quantile, generator=g).item()
    exact = (1.0 - math.log(alpha)) / rate
    assert est == pytest.approx(exact, rel=0.04)


@settings(max_examples=20, deadline=None)
@given(alpha=alphas)
def test_fractions_lie_in_the_upper_tail(alpha):
    tau = cvar_fractions(alpha, (10_000,), generator=torch.Generator().manual_seed(3))
    assert tau.min() >= 1.0 - alpha - 1e-7 and tau.max() <= 1.0
    assert tau.mean().item() == pytest.approx(1.0 - alpha / 2, abs=0.02 * alpha + 1e-3)


def test_alpha_one_gives_the_mean():
    mean = torch.randn(5, 1)
    var = torch.rand(5, 1) * 4
    assert gaussian_cvar_coefficient(1.0) == 0.0
    assert torch.equal(gaussian_cvar(mean, var, 1.0), mean)
    assert torch.equal(GaussianCVaR(1.0)(mean, var), mean)
    # quantile sample mean with tau ~ U([0, 1]) at alpha = 1: the mean of the distribution
    g = torch.Generator().manual_seed(4)
    est = QuantileCVaR(1.0, num_samples=200_000)(lambda t: 3.0 + 2.0 * normal_icdf(t.double()), generator=g)
    assert est.item() == pytest.approx(3.0, abs=0.02)


def test_batched_shapes_and_zero_variance():
    mean = torch.zeros(4, 3, 2)
    var = torch.zeros(4, 3, 2, requires_grad=True)
    out = gaussian_cvar(mean, var, 0.1)
    assert out.shape == (4, 3, 2) and torch.isfinite(out).all()
    out.sum().backward()
    assert torch.isfinite(var.grad).all()
    q = QuantileCVaR(0.5, num_samples=7)(lambda tau: tau.unsqueeze(-1).expand(*tau.shape, 2), batch_shape=(4, 3))
    assert q.shape == (4, 3, 2)
    assert quantile_cvar(torch.ones(4, 7, 2), dim=1).shape == (4, 2)


@pytest.mark.parametrize("alpha", [0.0, -0.1, 1.5, float("nan")])
def test_bad_alpha_is_refused(alpha):
    with pytest.raises(ValueError, match="alpha"):
        gaussian_cvar(torch.zeros(1), torch.ones(1), alpha)
    with pytest.raises(ValueError, match="alpha"):
        QuantileCVaR(alpha)
    with pytest.raises(ValueError, match="alpha"):
        cvar_fractions(alpha, (3,))

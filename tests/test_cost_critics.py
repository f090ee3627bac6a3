"""Gaussian and IQN cost critics: targets, convergence to known distributions, robustness, builder."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from torchrl_safe.modules import build_gaussian_cost_critic, build_quantile_cost_critic
from torchrl_safe.modules.quantile_network import cosine_features, cosine_table
from torchrl_safe.modules.risk import gaussian_cvar
from torchrl_safe.objectives import (
    ExpectedCostLoss,
    GaussianCostLoss,
    QuantileCostLoss,
    huber_quantile_loss,
    make_cost_critic,
    split_critic_config,
)


def transitions(obs, cost, terminated, next_obs=None, action_dim=1):
    B = obs.shape[0]
    return TensorDict(
        {
            "observation": obs,
            "action": torch.zeros(B, action_dim),
            "next": {
                "observation": obs if next_obs is None else next_obs,
                "action": torch.zeros(B, action_dim),
                "cost": cost,
                "terminated": terminated,
            },
        },
        [B],
    )


def constant_gaussian(q0: float, v0: float, gamma=0.9, **kwargs) -> GaussianCostLoss:
    """A Gaussian critic whose online and target networks output Q = q0, V = v0 everywhere."""
    net = build_gaussian_cost_critic(2, 1, (8,))
    with torch.no_grad():
        for mlp, value in ((net.module.mean, q0), (net.module.variance, math.log(math.expm1(v0)))):
            mlp[-1].weight.zero_()
            mlp[-1].bias.fill_(value)
    return GaussianCostLoss(net, gamma=gamma, **kwargs)


def test_gaussian_targets_follow_eq_3_5_and_3_6():
    q0, v0, g = 2.0, 3.0, 0.9
    obs = torch.eye(2)
    cost = torch.tensor([[1.0], [0.5]])
    term = torch.tensor([[False], [True]])
    td = transitions(obs, cost, term)
    for mask in (True, False):
        loss = constant_gaussian(q0, v0, g, mask_variance_target=mask)
        ym, yv = loss.targets(td, torch.full((2, 1), q0))
        assert torch.allclose(ym, torch.tensor([[1.0 + g * q0], [0.5]]))
        boot = lambda c: 2 * g * c * q0 + g * g * (v0 + q0**2)  # noqa: E731
        expected_terminal = 0.25 + (0.0 if mask else boot(0.5)) - q0**2
        expected = torch.tensor([[1.0 + boot(1.0) - q0**2], [expected_terminal]]).clamp(1e-8, 1e8)
        assert torch.allclose(yv, expected)


def train(loss, make_batch, steps, lr=3e-3, tau=0.05):
    optim = torch.optim.Adam(loss.parameters(), lr=lr)
    updater = SoftUpdate(loss, tau=tau)
    for _ in range(steps):
        out = loss(make_batch())
        optim.zero_grad()
        out["loss_cost"].backward()
        optim.step()
        updater.step()
    return loss


def test_gaussian_variance_target_averages_to_the_variance_of_a_two_step_chain():
    # s0 --c0 ~ U(1, 2)--> s1 --c1 ~ U(0, 10)--> end.  At s1: Q = 5, V = 100/12.
    # C(s0) = c0 + g C(s1): mean 1.5 + 5g, variance 1/12 + g^2 100/12.  With the exact
    # values at s1 in the target networks and the exact Q(s0), the average of the sampled
    # variance targets (eq 3.6) is Var C(s0).  (The targets stay positive, so no clipping.)
    g = 0.9
    loss = constant_gaussian(5.0, 100 / 12, g)
    B = 200_000
    gen = torch.Generator().manual_seed(0)
    c0 = 1 + torch.rand(B, 1, generator=gen)
    td = transitions(torch.ones(B, 2), c0, torch.zeros(B, 1, dtype=torch.bool))
    q0 = 1.5 + 5 * g
    ym, yv = loss.targets(td, torch.full((B, 1), q0))
    assert (yv > 1e-3).all()
    assert ym.mean().item() == pytest.approx(q0, abs=0.01)
    assert yv.mean().item() == pytest.approx(1 / 12 + g * g * 100 / 12, rel=0.01)


def test_gaussian_critic_learns_the_mean_and_a_positive_variance():
    torch.manual_seed(0)
    loss = GaussianCostLoss(build_gaussian_cost_critic(2, 1, (16,)), gamma=0.9)

    def batch(B=64):
        return transitions(torch.ones(B, 2), 2.0 + torch.rand(B, 1), torch.ones(B, 1, dtype=torch.bool))

    train(loss, batch, 400, lr=1e-2)
    with torch.no_grad():
        mean, var = loss._mean_var(batch(4), loss.cost_network_params)
    assert mean.mean().item() == pytest.approx(2.5, abs=0.1)
    assert (var > 0).all() and var.mean().item() < 1.0


def bimodal_costs(B):
    # cost = 0 w.p. 1/2, else U(8, 10): quantiles 0 (tau < 1/2) and 8 + 4 (tau - 1/2); CVaR_0.1 = 9.8
    high = torch.rand(B, 1) < 0.5
    return torch.where(high, 8 + 2 * torch.rand(B, 1), torch.zeros(B, 1))


@pytest.mark.parametrize("fractions", ["uniform", "random_width"])
def test_iqn_converges_to_the_quantiles_of_a_fixed_distribution(fractions):
    torch.manual_seed(0)
    loss = QuantileCostLoss(
        build_quantile_cost_critic(1, 1, (32, 32), embedding_dim=16), gamma=0.9, kappa=0.1, fractions=fractions
    )

    def batch(B=64):
        return transitions(torch.ones(B, 1), bimodal_costs(B), torch.ones(B, 1, dtype=torch.bool))

    train(loss, batch, 800, lr=5e-3)
    td = transitions(torch.ones(1, 1), torch.zeros(1, 1), torch.ones(1, 1, dtype=torch.bool))
    taus = torch.tensor([[0.25, 0.6, 0.75, 0.9]])
    with torch.no_grad():
        z = loss.quantiles(td, taus)[0, :, 0]
        cvar = torch.stack([loss.risk(td, 0.1) for _ in range(50)]).mean()
        mean = torch.stack([loss.risk(td, 1.0) for _ in range(50)]).mean()
    assert z.tolist() == pytest.approx([0.0, 8.4, 9.0, 9.6], abs=0.5)
    assert cvar.item() == pytest.approx(9.8, abs=0.4)
    assert mean.item() == pytest.approx(4.5, abs=0.4)
    # the Gaussian fit of the same distribution puts CVaR_0.1 elsewhere: IQN sees the tail
    g = gaussian_cvar(torch.tensor(4.5), torch.tensor(0.5 * 81 + 0.5 * (81 + 1 / 3) - 4.5**2 + 0.5 * 0), 0.1)
    assert abs(g.item() - 9.8) > 1.0


def test_huber_quantile_loss_matches_eq_2_11():
    rho = torch.tensor([-3.0, -0.5, 0.5, 3.0])
    tau = torch.tensor(0.3)
    out = huber_quantile_loss(rho, tau, kappa=1.0)
    expected = torch.tensor([0.7 * 2.5, 0.7 * 0.125, 0.3 * 0.125, 0.3 * 2.5])
    assert torch.allclose(out, expected)
    assert torch.allclose(huber_quantile_loss(rho, tau, kappa=2.0), torch.tensor([0.7 * 2, 0.7 * 0.0625, 0.3 * 0.0625, 0.3 * 2]))
    assert torch.allclose(huber_quantile_loss(rho, tau, kappa=0.0), torch.tensor([2.1, 0.35, 0.15, 0.9]))


@pytest.mark.parametrize("n", [1, 3, 64, 512])
def test_cosine_table_matches_the_cosines(n):
    tau = torch.cat([torch.rand(497), torch.tensor([0.0, 1.0, 0.5])])
    exact = torch.cos(math.pi * tau.double().unsqueeze(-1) * torch.arange(1, n + 1, dtype=torch.float64))
    table = cosine_table(tau.reshape(-1, 1), n)
    assert table.shape == (n, tau.numel()) and table.is_contiguous()
    assert (table.T.double() - exact).abs().max() < (2e-5 if n <= 64 else 2e-4)
    assert cosine_features(tau.reshape(5, -1, 1), n).shape == (5, tau.numel() // 5, 1, n)
    tau_grad = tau.clone().requires_grad_()
    cosine_features(tau_grad, n).sum().backward()  # a differentiable path when tau needs a gradient
    assert torch.isfinite(tau_grad.grad).all()


@pytest.mark.parametrize("head", [(), (8,)])
@pytest.mark.parametrize("shared", [False, True])
def test_compiled_quantile_parts_equal_the_module(head, shared):
    """The loss's tensor path (folded linear head, one-set-for-all-rows product) computes the module's maths."""
    torch.manual_seed(0)
    td_net = build_quantile_cost_critic(3, 2, (16, 12), embedding_dim=10, head_hidden_sizes=head, num_constraints=2)
    net = td_net.module
    parts = net.compile_parts(())
    params = TensorDict.from_module(net)
    p = parts.params(params)
    obs, act = torch.randn(4, 6, 3), torch.randn(4, 6, 2)
    tau = torch.rand(1, 1, 5) if shared else torch.rand(4, 6, 5)
    fast = parts.quantiles(p, parts.features(p, obs, act), tau)
    slow = net(obs, act, tau.expand(4, 6, 5))
    assert fast.shape == slow.shape == (4, 6, 5, 2)
    assert torch.allclose(fast, slow, atol=1e-5)
    fast.sum().backward()
    grads = [t.grad.clone() for t in params.values(True, True)]
    for t in params.values(True, True):
        t.grad = None
    slow.sum().backward()
    for g, t in zip(grads, params.values(True, True)):
        assert torch.allclose(g, t.grad, atol=1e-4)


@pytest.mark.parametrize("kappa", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("fractions", ["uniform", "random_width"])
def test_quantile_loss_is_eq_4_3_elementwise(kappa, fractions):
    """The fused per-row loss equals the elementwise Huber quantile loss with its averages."""
    torch.manual_seed(0)
    loss = QuantileCostLoss(build_quantile_cost_critic(1, 1, (8,)), kappa=kappa, fractions=fractions,
                            num_quantiles=6, num_target_quantiles=4)
    B = 5
    z, target = torch.randn(B, 6, 1, requires_grad=True), torch.randn(B, 4, 1)
    tau, w = torch.rand(B, 6), torch.rand(B, 4).softmax(-1)
    rho = target.unsqueeze(-3) - z.unsqueeze(-2)  # [B, N, N', 1]
    tau_i = tau[..., None, None]
    if fractions == "uniform":
        ref = huber_quantile_loss(rho, tau_i, kappa).mean(-2).sum(-2)
    else:
        ref = (huber_quantile_loss(rho, tau_i, kappa, normalise=False) * w[:, None, :, None]).sum(-2).mean(-2)
    out = loss._quantile_loss(z, target, tau, w)
    assert torch.allclose(out, ref, atol=1e-6)
    g_out, = torch.autograd.grad(out.sum(), z)
    g_ref, = torch.autograd.grad(ref.sum(), z)
    assert torch.allclose(g_out, g_ref, atol=1e-6)


@pytest.mark.parametrize("name", ["expected", "gaussian", "iqn"])
def test_no_nan_under_extreme_inputs(name):
    torch.manual_seed(0)
    critic = make_cost_critic(name, 3, 2, (16, 16), gamma=0.99)
    if name == "gaussian":  # force the variance to its floor (zero-variance network)
        with torch.no_grad():
            for params in (critic.cost_network_params, critic.target_cost_network_params):
                for key, value in params.items(True, True):
                    if key[1] == "variance" and key[-1] == "bias" and value.shape[-1] == 1:
                        value.fill_(-1e4)
    B = 64
    td = transitions(torch.randn(B, 3) * 1e3, torch.full((B, 1), 1e6), torch.rand(B, 1) < 0.5, action_dim=2)
    td["next", "cost"][:8] = 0.0
    out, risk_buffer, risk_pi = critic.loss_and_risks(td, torch.rand(B, 2, requires_grad=True), 0.1)
    assert torch.isfinite(out["loss_cost"]) and torch.isfinite(risk_buffer).all() and torch.isfinite(risk_pi).all()
    (out["loss_cost"] + risk_pi.sum()).backward()
    for p in critic.parameters():
        if p.grad is not None:
            assert torch.isfinite(p.grad).all()


def test_builder_refuses_unknown_names_and_settings():
    with pytest.raises(ValueError, match="critic='x' is not allowed; allowed: expected, gaussian, iqn"):
        make_cost_critic("x", 3, 2)
    with pytest.raises(ValueError, match="num_quantiles"):
        make_cost_critic("gaussian", 3, 2, num_quantiles=3)
    with pytest.raises(ValueError, match="fractions"):
        make_cost_critic("iqn", 3, 2, fractions="fixed")
    with pytest.raises(ValueError, match="kappa"):
        make_cost_critic("iqn", 3, 2, kappa=-1.0)
    assert isinstance(make_cost_critic("expected", 3, 2, safety_lr_multiplier=5.0), ExpectedCostLoss)


def test_conf_critic_nodes_build():
    from omegaconf import OmegaConf

    from pathlib import Path

    conf_dir = Path(__file__).resolve().parents[1] / "conf" / "critic"
    files = sorted(conf_dir.glob("*.yaml"))
    assert {f.stem for f in files} == {"expected", "gaussian", "iqn"}
    for f in files:
        node = OmegaConf.to_container(OmegaConf.load(f))["critic"]
        name, critic_cfg, lagrangian = split_critic_config(node)
        assert name == f.stem
        assert set(lagrangian) >= {"safety_lr_multiplier", "damping_scale"}
        critic = make_cost_critic(name, 3, 2, (16, 16), **critic_cfg)
        assert critic.__class__.__name__ == {"expected": "ExpectedCostLoss", "gaussian": "GaussianCostLoss", "iqn": "QuantileCostLoss"}[name]

"""CPO: the closed-form step against brute force, and the updater's step on a policy whose KL is exactly quadratic."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import IndependentNormal, MLP, ProbabilisticActor, ValueOperator

from torchrl_safe.objectives.cpo import CPOLoss, CPOUpdater, conjugate_gradient, cpo_step



@pytest.fixture(autouse=True)
def _float64():
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(torch.float32)


def brute_force(g, b, c, H, delta, n=1500):
    """min g.x s.t. c + b.x <= 0 and x'Hx/2 <= delta over a polar grid of the trust region."""
    L = torch.linalg.cholesky(torch.linalg.inv(H))  # x = sqrt(2 delta) L u, |u| <= 1
    rho = torch.linspace(0, 1, n).sqrt()[:, None]
    phi = torch.linspace(0, 2 * math.pi, n)[None, :]
    u = torch.stack([(rho * phi.cos()).reshape(-1), (rho * phi.sin()).reshape(-1)], -1)
    x = math.sqrt(2 * delta) * u @ L.T
    feasible = c + x @ b <= 0
    if not feasible.any():
        return None
    obj = torch.where(feasible, x @ g, torch.full_like(x[:, 0], math.inf))
    return x[obj.argmin()]


def test_conjugate_gradient_solves_spd_system():
    A = torch.tensor([[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 2.0]])
    b = torch.tensor([1.0, -2.0, 0.5])
    x = conjugate_gradient(lambda v: A @ v, b, iters=10)
    assert torch.allclose(A @ x, b, atol=1e-8)


@pytest.mark.parametrize("case_c", [-0.5, -0.05, 0.0, 0.05, 0.15])
def test_step_matches_brute_force_and_meets_both_constraints(case_c):
    torch.manual_seed(3)
    H = torch.tensor([[2.0, 0.3], [0.3, 0.7]])
    g = torch.tensor([-1.0, -0.4])   # loss gradient: the step goes along -g
    b = torch.tensor([0.2, 1.0])     # cost-surrogate gradient
    delta = 0.01
    x, info = cpo_step(g, b, case_c, lambda v: H @ v, delta)
    assert 0.5 * x @ H @ x <= delta * (1 + 1e-6)       # the KL bound
    assert case_c + x @ b <= 1e-6                      # the linearised constraint
    ref = brute_force(g, b, case_c, H, delta)
    assert ref is not None
    assert float(g @ x) <= float(g @ ref) + 1e-4       # as good as the best grid point
    assert torch.allclose(x, ref, atol=5e-3)
    s = float(b @ torch.linalg.solve(H, b))
    expected_case = 3 if case_c < 0 and 2 * delta - case_c ** 2 / s < 0 else (2 if case_c < 0 else 1)
    assert info["optim_case"] == expected_case


def test_infeasible_case_takes_the_pure_recovery_step():
    H = torch.eye(2) * 1.5
    g, b, delta = torch.tensor([-1.0, 0.0]), torch.tensor([0.0, 1.0]), 0.01
    c = 1.0  # no point of the trust region satisfies c + b.x <= 0
    x, info = cpo_step(g, b, c, lambda v: H @ v, delta)
    assert info["optim_case"] == 0
    w = torch.linalg.solve(H, b)
    expected = -math.sqrt(2 * delta / float(b @ w)) * w  # min b.x on the trust region's boundary
    assert torch.allclose(x, expected, atol=1e-8)
    assert 0.5 * x @ H @ x == pytest.approx(delta, rel=1e-6)


class _MeanPolicy(nn.Module):
    """A state-free Gaussian N(theta, sigma^2 I): its mean KL is exactly |dtheta|^2 / (2 sigma^2)."""

    def __init__(self, sigma):
        super().__init__()
        self.theta = nn.Parameter(torch.zeros(2))
        self.sigma = sigma

    def forward(self, obs):
        loc = self.theta.expand(*obs.shape[:-1], 2)
        return loc, torch.full_like(loc, self.sigma)


def _toy_loss(sigma=1.0, cost_limit=10.0):
    module = TensorDictModule(_MeanPolicy(sigma), in_keys=["observation"], out_keys=["loc", "scale"])
    actor = ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=["action"],
                               distribution_class=IndependentNormal, return_log_prob=True,
                               log_prob_key="action_log_prob")
    critic = ValueOperator(MLP(in_features=1, out_features=1, num_cells=[4]), in_keys=["observation"])
    cost_critic = ValueOperator(MLP(in_features=1, out_features=1, num_cells=[4]), in_keys=["observation"],
                                out_keys=["cost_value"])
    return CPOLoss(actor, critic, cost_critic, cost_limit=cost_limit)


def _toy_batch(loss, gamma_r=1.0, beta=1.0):
    # Two samples at theta + e1 and theta + e2: grad E[rho A^r] = gamma_r (1, 1), grad E[rho A^c] = beta (0, 1).
    actions = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    td = TensorDict({"observation": torch.zeros(2, 1), "action": actions,
                     "loc": torch.zeros(2, 2), "scale": torch.ones(2, 2),
                     "advantage": torch.full((2, 1), 2 * gamma_r), "cost_advantage": torch.tensor([[0.0], [2 * beta]])},
                    batch_size=[2])
    dist = IndependentNormal(td["loc"], td["scale"])
    td["action_log_prob"] = dist.log_prob(actions)
    return td


@pytest.mark.parametrize("episode_cost, expected_case", [(9.0, 3), (10.08, 1), (30.0, 0)])
def test_updater_step_on_quadratic_kl(episode_cost, expected_case):
    loss = _toy_loss()
    td = _toy_batch(loss)
    delta = 0.01
    upd = CPOUpdater(loss, target_kl=delta, damping=0.0)
    info = upd.step(td, episode_cost=episode_cost, episode_length=1.0)
    theta = loss.actor_network.module[0].module.theta.detach()  # the step dtheta (theta started at 0)
    assert info["optim_case"] == expected_case
    c = episode_cost - 10.0
    R = math.sqrt(2 * delta)
    assert 0.5 * float(theta @ theta) <= delta * (1 + 1e-6)  # KL bound (H = I)
    assert info["kl"] == pytest.approx(0.5 * float(theta @ theta), rel=1e-6)
    j = info["backtrack_iters"]
    assert j >= 0
    shrink = 0.8 ** j
    if expected_case == 3:  # constraint inactive: the TRPO step along (1, 1)
        expected = torch.tensor([R, R]) / math.sqrt(2)
    elif expected_case == 1:  # active: dtheta_2 = -c (linearised cost c + dtheta_2 <= 0), dtheta_1 on the boundary
        expected = torch.tensor([math.sqrt(R ** 2 - c ** 2), -c])
        assert c + float(theta[1]) <= 1e-6 or j > 0   # the linearised constraint (the full step meets it)
    else:  # infeasible: the recovery step, cost only
        expected = torch.tensor([0.0, -R])
    assert torch.allclose(theta, shrink * expected, atol=1e-6)


def test_updater_keeps_old_parameters_when_the_line_search_fails():
    loss = _toy_loss()
    td = _toy_batch(loss)
    upd = CPOUpdater(loss, target_kl=0.01, damping=0.0, backtrack_iters=0)
    info = upd.step(td, episode_cost=9.0, episode_length=1.0)
    assert info["backtrack_iters"] == -1
    assert torch.equal(loss.actor_network.module[0].module.theta.detach(), torch.zeros(2))


def test_cpo_loss_refuses_several_constraints_and_checks_keys():
    loss = _toy_loss()
    with pytest.raises(ValueError, match="one cost constraint"):
        CPOLoss(loss.actor_network, loss.critic_network, loss.cost_critic_network, cost_limit=[1.0, 2.0])
    with pytest.raises(ValueError, match="unknown keys"):
        loss.set_keys(cots="x")
    loss.set_keys(cost_advantage="cadv")
    td = _toy_batch(loss)
    td.rename_key_("cost_advantage", "cadv")
    surr, csurr, kl = loss.surrogates(td)
    assert float(csurr) == pytest.approx(1.0)  # mean(rho * [0, 2]) at rho = 1
    assert float(kl) == 0.0

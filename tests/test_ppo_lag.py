"""PPO-Lagrangian loss: shapes with M constraints, the penalised objective, set_keys, the multiplier's direction."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import MLP, ValueOperator

from torchrl_safe.modules import build_gaussian_actor
from torchrl_safe.objectives.ppo_lag import PPOLagLoss, normalize_advantages


def _nets(obs_dim=3, m=1):
    torch.manual_seed(0)
    actor = build_gaussian_actor(obs_dim, 2, (8,), "tanh", zero_init_mean=False)
    critic = ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=[8]), in_keys=["observation"])
    cost_critic = ValueOperator(MLP(in_features=obs_dim, out_features=m, num_cells=[8]), in_keys=["observation"],
                                out_keys=["cost_value"])
    return actor, critic, cost_critic


def _rollout(actor, B=3, T=6, m=1, obs_dim=3):
    g = torch.Generator().manual_seed(1)
    td = TensorDict({"observation": torch.randn(B, T, obs_dim, generator=g)}, batch_size=[B, T])
    with torch.no_grad():
        actor(td)
    done = torch.zeros(B, T, 1, dtype=torch.bool)
    done[:, -1] = True
    done[0, 2] = True
    td["next"] = TensorDict({
        "observation": torch.randn(B, T, obs_dim, generator=g),
        "reward": torch.randn(B, T, 1, generator=g),
        "cost": torch.rand(B, T, m, generator=g),
        "done": done, "terminated": done.clone(),
    }, batch_size=[B, T])
    return td


def test_shapes_with_two_constraints():
    actor, critic, cost_critic = _nets(m=2)
    loss = PPOLagLoss(actor, critic, cost_critic, cost_limit=[5.0, 7.0])
    td = _rollout(actor, m=2)
    loss.compute_advantages(td)
    assert td["advantage"].shape == (3, 6, 1)
    assert td["cost_advantage"].shape == (3, 6, 2)
    assert td["cost_value_target"].shape == (3, 6, 2)
    # normalised as safety-starter-agents: reward advantages standardised, cost advantages centred only
    assert float(td["advantage"].mean()) == pytest.approx(0.0, abs=1e-5)
    assert float(td["advantage"].std(unbiased=False)) == pytest.approx(1.0, abs=1e-4)
    assert torch.allclose(td["cost_advantage"].reshape(-1, 2).mean(0), torch.zeros(2), atol=1e-5)
    out = loss(td)
    assert out["loss_objective"].shape == ()
    assert out["cost_surrogate"].shape == (2,)
    assert out["penalty"].shape == (2,)
    assert out["loss_cost_critic"].shape == ()
    total = out["loss_objective"] + out["loss_critic"] + out["loss_cost_critic"]
    total.backward()
    assert cost_critic.module[0].weight.grad is not None and cost_critic.module[0].weight.grad.abs().sum() > 0


@pytest.mark.parametrize("form", ["objective", "advantage"])
def test_penalised_objective_at_the_behaviour_policy(form):
    actor, critic, cost_critic = _nets(m=1)
    loss = PPOLagLoss(actor, critic, cost_critic, cost_limit=5.0, penalty_init=0.5, penalty_form=form)
    td = _rollout(actor)
    td["advantage"] = torch.linspace(-1, 2, 18).reshape(3, 6, 1)
    td["cost_advantage"] = torch.linspace(0, 3, 18).reshape(3, 6, 1)
    out = loss.policy_loss(td)
    assert float(out["penalty"]) == pytest.approx(0.5, rel=1e-5)
    # ratio = 1: -(E[A_r] - nu E[A_c]) / (1 + nu)
    expected = -(td["advantage"].mean() - 0.5 * td["cost_advantage"].mean()) / 1.5
    assert float(out["loss_objective"]) == pytest.approx(float(expected), rel=1e-5)
    assert float(out["kl"]) == pytest.approx(0.0, abs=1e-7)


def test_multiplier_moves_towards_the_constraint_per_constraint():
    for multiplier in ("softplus", "clamp"):
        actor, critic, cost_critic = _nets(m=2)
        loss = PPOLagLoss(actor, critic, cost_critic, cost_limit=[25.0, 25.0], multiplier=multiplier)
        opt = torch.optim.Adam([loss.penalty_param], lr=0.05)
        before = loss.penalty.detach().clone()
        assert torch.allclose(before, torch.ones(2), atol=1e-5)  # penalty_init = 1
        for _ in range(3):
            opt.zero_grad()
            loss.multiplier_loss(torch.tensor([40.0, 10.0])).backward()  # constraint 0 violated, 1 satisfied
            opt.step()
            loss.project_multiplier()
        after = loss.penalty.detach()
        assert after[0] > before[0] and after[1] < before[1], multiplier


def test_clamp_multiplier_stays_non_negative():
    actor, critic, cost_critic = _nets()
    loss = PPOLagLoss(actor, critic, cost_critic, cost_limit=25.0, multiplier="clamp", penalty_init=0.01)
    opt = torch.optim.SGD([loss.penalty_param], lr=1.0)
    opt.zero_grad()
    loss.multiplier_loss(0.0).backward()  # far below d: a big step down
    opt.step()
    loss.project_multiplier()
    assert float(loss.penalty_param) == 0.0


def test_set_keys_moves_the_cost_entries():
    actor, critic, cost_critic = _nets()
    loss = PPOLagLoss(actor, critic, cost_critic, cost_limit=5.0)
    loss.set_keys(cost="penalty_signal", cost_advantage="cadv", cost_value="vc", cost_value_target="vc_target")
    td = _rollout(actor)
    td["next"].rename_key_("cost", "penalty_signal")
    loss.compute_advantages(td)
    assert "cadv" in td.keys() and "vc_target" in td.keys() and "cost_advantage" not in td.keys()
    out = loss(td)
    assert torch.isfinite(out["loss_objective"])


def test_bad_settings_are_refused():
    actor, critic, cost_critic = _nets()
    with pytest.raises(ValueError, match="multiplier"):
        PPOLagLoss(actor, critic, cost_critic, multiplier="exp")
    with pytest.raises(ValueError, match="penalty_form"):
        PPOLagLoss(actor, critic, cost_critic, penalty_form="reward")


def test_normalize_advantages_leaves_cost_scale():
    td = TensorDict({"advantage": torch.tensor([[1.0], [3.0]]), "cost_advantage": torch.tensor([[2.0], [6.0]])},
                    batch_size=[2])
    normalize_advantages(td)
    assert torch.allclose(td["advantage"].squeeze(-1), torch.tensor([-1.0, 1.0]), atol=1e-6)
    assert torch.allclose(td["cost_advantage"].squeeze(-1), torch.tensor([-2.0, 2.0]))


def test_kl_is_measured_against_the_behaviour_policy_after_several_steps():
    # torchrl's ClipPPOLoss._log_weight runs the actor on the batch it is given, which wrote the
    # current loc/scale over the behaviour policy's: the KL (and PPOLagUpdater's early stop on it)
    # then compared the policy with itself and read ~0 however far it had moved.
    from torchrl_safe.objectives.ppo_lag import gaussian_kl
    from torchrl_safe.training.on_policy import PPOLagUpdater

    actor, critic, cost_critic = _nets(m=1)
    loss = PPOLagLoss(actor, critic, cost_critic, cost_limit=5.0)
    td = _rollout(actor)
    loc0, scale0 = td["loc"].clone(), td["scale"].clone()
    loss.compute_advantages(td)
    updater = PPOLagUpdater(loss, pi_lr=0.05, train_pi_iters=20, train_v_iters=1, target_kl=1e6)
    info = updater.update(td, torch.tensor([9.0]), torch.tensor([6.0]))
    assert torch.equal(td["loc"], loc0) and torch.equal(td["scale"], scale0)  # the batch keeps the old policy
    with torch.no_grad():
        new = actor(td.select("observation").clone())
    true_kl = float(gaussian_kl(loc0, scale0, new["loc"], new["scale"]).mean())
    assert true_kl > 1e-3
    assert info["kl"] == pytest.approx(true_kl, rel=1e-4)
    # and the early stop uses it: with target_kl far below that KL, the epoch stops early
    actor, critic, cost_critic = _nets(m=1)
    loss = PPOLagLoss(actor, critic, cost_critic, cost_limit=5.0)
    td = _rollout(actor)
    loss.compute_advantages(td)
    info = PPOLagUpdater(loss, pi_lr=0.05, train_pi_iters=20, train_v_iters=1, target_kl=true_kl / 20).update(
        td, torch.tensor([9.0]), torch.tensor([6.0]))
    assert info["stop_iter"] < 20

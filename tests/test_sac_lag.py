import pytest
import torch
from torchrl.objectives import SoftUpdate

from torchrl_safe.envs import make_env
from torchrl_safe.modules import build_state_action_critic, build_tanh_normal_actor
from torchrl_safe.objectives import SACLagLoss


@pytest.fixture
def setup():
    torch.manual_seed(0)
    env = make_env("spy_unimodal", batch_size=4, seed=0)
    actor = build_tanh_normal_actor(1, 1, 0.0, 1.0, (8, 8))
    q = build_state_action_critic(1, 1, (8, 8))
    c = build_state_action_critic(1, 1, (8, 8), out_key="cost_value")
    loss = SACLagLoss(actor, q, c, cost_limit=0.5, action_dim=1, damping_scale=10.0, safety_lr_multiplier=50.0)
    with torch.no_grad():
        data = env.rollout(50, actor, break_when_any_done=False).reshape(-1)
    return loss, data


GROUPS = {
    "loss_actor": {"actor_network_params"},
    "loss_qvalue": {"qvalue_network_params"},
    "loss_cost": {"cost_critic"},
    "loss_entropy": {"raw_entropy_weight"},
    "loss_safety": {"raw_safety_weight"},
}


@pytest.mark.parametrize("key", sorted(GROUPS))
def test_each_loss_reaches_only_its_parameters(setup, key):
    loss, data = setup
    loss.zero_grad()
    loss(data)[key].backward()
    touched = {name.split(".")[0] for name, p in loss.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert touched == GROUPS[key]


def test_no_gradient_reaches_target_parameters(setup):
    loss, data = setup
    out = loss(data)
    sum(v for k, v in out.items() if k.startswith("loss")).backward()
    for name in ("target_qvalue_network_params", "target_cost_network_params"):
        for p in getattr(loss, name).values(True, True):
            assert p.grad is None and not p.requires_grad


def test_soft_update_moves_every_target_and_safety_weight_direction(setup):
    loss, data = setup
    updater = SoftUpdate(loss, tau=0.5)
    before = {n: getattr(loss, n).clone() for n in ("target_qvalue_network_params", "target_cost_network_params")}
    opt = torch.optim.Adam(loss.param_groups(1e-2))
    groups = loss.param_groups(1e-2)
    assert groups[-1]["lr"] == pytest.approx(0.5) and groups[-1]["params"][0] is loss.raw_safety_weight
    for _ in range(3):
        out = loss(data)
        opt.zero_grad()
        sum(v for k, v in out.items() if k.startswith("loss")).backward()
        opt.step()
        updater.step()
    for name, old in before.items():
        new = getattr(loss, name)
        assert any(not torch.equal(a, b) for a, b in zip(old.values(True, True), new.values(True, True))), name
    # The critic in the cost-critic module and the loss's mirror are the same tensors.
    assert loss.target_cost_network_params is loss.cost_critic.target_cost_network_params


def test_safety_weight_rises_when_the_risk_exceeds_the_limit(setup):
    loss, data = setup
    with torch.no_grad():
        risk = loss.cost_critic.risk(data).mean()
    for limit, direction in ((risk.item() - 1.0, 1), (risk.item() + 1.0, -1)):
        loss.cost_limit.fill_(limit)
        loss.raw_safety_weight.grad = None
        loss(data)["loss_safety"].backward()
        # gradient descent moves raw omega against its gradient
        assert torch.sign(-loss.raw_safety_weight.grad).item() == direction


def test_fixed_weights_are_buffers_and_invalid_settings_fail():
    actor = build_tanh_normal_actor(1, 1, 0.0, 1.0, (4,))
    q = build_state_action_critic(1, 1, (4,))
    c = build_state_action_critic(1, 1, (4,), out_key="cost_value")
    loss = SACLagLoss(actor, q, c, cost_limit=1.0, action_dim=1, init_entropy_weight=1.0, fixed_entropy_weight=True)
    assert loss.entropy_weight.item() == pytest.approx(1.0)
    assert "raw_entropy_weight" not in dict(loss.named_parameters())
    with pytest.raises(ValueError, match="risk-neutral"):
        SACLagLoss(actor, q, c, cost_limit=1.0, action_dim=1, alpha=0.5)
    from torchrl_safe.objectives import ExpectedCostLoss, WCSACLoss

    with pytest.raises(ValueError, match=r"alpha=0.0 is not allowed"):
        WCSACLoss(actor, q, ExpectedCostLoss(c), cost_limit=1.0, alpha=0.0, action_dim=1)


@pytest.mark.parametrize("where", ["buffer", "policy"])
def test_safety_weight_loss_reads_the_risk_where_safety_actions_says(setup, monkeypatch, where):
    """Eq 3.14 with a ~ pi (safety_actions="policy", the text) or at the stored actions ("buffer", published)."""
    base, data = setup
    data = data.clone().set("action", torch.rand(data["action"].shape, generator=torch.Generator().manual_seed(0)))
    actor = build_tanh_normal_actor(1, 1, 0.0, 1.0, (8, 8))
    q = build_state_action_critic(1, 1, (8, 8))
    c = build_state_action_critic(1, 1, (8, 8), out_key="cost_value")
    loss = SACLagLoss(actor, q, c, cost_limit=0.5, action_dim=1, damping_scale=10.0, safety_actions=where)
    loss.load_state_dict(base.state_dict())
    monkeypatch.setattr(torch, "randn_like", torch.zeros_like)  # the actor's draw is its mode: a = tanh(loc) on [0, 1]
    with torch.no_grad():
        loc = actor.get_dist(data.select("observation")).loc
        at_policy = data.clone().set("action", 0.5 * torch.tanh(loc) + 0.5)
        risk = loss.cost_critic.risk(at_policy if where == "policy" else data).reshape(-1)
        other = loss.cost_critic.risk(data if where == "policy" else at_policy).reshape(-1)
        assert (risk.mean() - other.mean()).abs() > 1e-3  # the two places differ here
        out = loss(data)
        omega = loss.safety_weight.detach()
    torch.testing.assert_close(out["loss_safety"], (omega * (0.5 - risk)).mean(), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="safety_actions='actor' is not allowed"):
        SACLagLoss(actor, q, c, cost_limit=0.5, action_dim=1, safety_actions="actor")

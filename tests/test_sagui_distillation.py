"""DistillationLoss (eq 5.6): the KL weight by regularization, the augmented reward, importance weights,
and a toy problem where the gradient pulls the student toward the guide."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_safe.collectors import tanh_normal_log_prob
from torchrl_safe.modules import build_state_action_critic, build_tanh_normal_actor
from torchrl_safe.objectives import ExpectedCostLoss
from torchrl_safe.objectives.distillation import DistillationLoss


def make_loss(regularization="sagui", seed=0, **kwargs):
    torch.manual_seed(seed)
    actor = build_tanh_normal_actor(1, 1, -1.0, 1.0, (16,))
    q = build_state_action_critic(1, 1, (16,))
    c = build_state_action_critic(1, 1, (16,), out_key="cost_value")
    return DistillationLoss(
        actor, q, ExpectedCostLoss(c), cost_limit=1.0, regularization=regularization, action_dim=1, **kwargs
    )


GUIDE_LOC, GUIDE_SCALE = 1.0, 0.2  # the guide's mode action is near tanh(1) = 0.76


def toy_batch(n=64, ratio=None):
    a = torch.rand(n, 1) * 2 - 1
    glp = tanh_normal_log_prob(a, torch.full((n, 1), GUIDE_LOC), torch.full((n, 1), GUIDE_SCALE))
    done = torch.ones(n, 1, dtype=torch.bool)
    return TensorDict(
        {
            "observation": torch.ones(n, 1),
            "action": a,
            "guide_log_prob": glp,
            "importance_ratio": torch.ones(n, 1) if ratio is None else ratio,
            "next": {"observation": torch.ones(n, 1), "reward": torch.zeros(n, 1), "cost": torch.zeros(n, 1),
                     "terminated": done, "done": done},
        },
        [n],
    )


def train(loss, steps=120):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny nets: threads only add overhead on shared cores
    try:
        return _train(loss, steps)
    finally:
        torch.set_num_threads(threads)


def _train(loss, steps):
    opt = torch.optim.Adam(loss.parameters(), lr=5e-3)
    for _ in range(steps):
        out = loss(toy_batch())
        total = sum(v for k, v in out.items() if k.startswith("loss"))
        opt.zero_grad()
        total.backward()
        opt.step()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        return loss.actor_network(TensorDict({"observation": torch.ones(1, 1)}, [1]))["action"].item()


def test_distillation_moves_the_student_toward_the_guide():
    # Reward 0, one-step episodes: only the KL-to-guide reward can pull the student anywhere.
    guided = train(make_loss("fixreg", kl_weight=1.0, fixed_safety_weight=True))
    unguided = train(make_loss("none", fixed_safety_weight=True))
    guide_action = math.tanh(GUIDE_LOC)
    assert abs(guided - guide_action) < 0.3
    assert abs(unguided) < 0.3
    assert abs(guided - guide_action) < abs(unguided - guide_action) - 0.3


def test_kl_weight_of_each_regularization():
    omega = make_loss("sagui").safety_weight.item()
    assert make_loss("sagui").kl_weight.item() == pytest.approx(omega)
    assert make_loss("published").kl_weight.item() == pytest.approx(0.1 * omega + 0.01)
    assert make_loss("fixreg", kl_weight=0.3).kl_weight.item() == pytest.approx(0.3)
    assert make_loss("none").kl_weight.item() == 0.0
    dec = make_loss("decreg", kl_weight=0.4)
    assert dec.kl_weight.item() == pytest.approx(0.4)
    dec.set_progress(0.75)
    assert dec.kl_weight.item() == pytest.approx(0.1)
    with pytest.raises(ValueError, match="regularization='kl'"):
        make_loss("kl")
    with pytest.raises(ValueError, match="fraction=2"):
        dec.set_progress(2)


def test_augmented_reward_and_entropy_weight():
    loss = make_loss("fixreg", kl_weight=0.5)
    td = toy_batch(8)
    td["next", "reward"] = torch.full((8, 1), 3.0)
    assert torch.allclose(loss._reward(td), 3.0 + 0.5 * td["guide_log_prob"])
    assert loss._target_entropy_weight().item() == pytest.approx(loss.entropy_weight.item() + 0.5)
    none = make_loss("none")
    assert torch.equal(none._reward(td), td["next", "reward"])
    clipped = make_loss("fixreg", kl_weight=1.0, guide_log_prob_min=-2.0)
    td["guide_log_prob"] = torch.full((8, 1), -100.0)
    assert torch.allclose(clipped._reward(td), torch.full((8, 1), 1.0))
    with pytest.raises(KeyError, match="guide_log_prob"):
        loss._reward(td.exclude("guide_log_prob"))


def test_importance_ratios_weight_critic_and_actor_losses():
    loss = make_loss("sagui")
    td = toy_batch(32)
    outs = []
    for scale in (1.0, 0.5):
        torch.manual_seed(3)
        b = td.clone()
        b["importance_ratio"] = torch.full((32, 1), scale)
        outs.append(loss(b))
    for key in ("loss_qvalue", "loss_cost", "loss_actor"):
        assert outs[1][key].item() == pytest.approx(0.5 * outs[0][key].item(), rel=1e-4), key
    # A zero ratio removes a sample's critic gradient entirely.
    b = td.clone()
    b["importance_ratio"] = torch.zeros(32, 1)
    out = loss(b)
    assert out["loss_qvalue"].item() == 0.0 and out["loss_cost"].item() == 0.0


def test_decreg_decays_with_gradient_steps():
    loss = make_loss("decreg", kl_weight=1.0, decay_updates=4)
    weights = [loss(toy_batch(8))["kl_weight"].item() for _ in range(6)]
    assert weights == pytest.approx([1.0, 0.75, 0.5, 0.25, 0.0, 0.0])


@pytest.mark.parametrize("critic", ["gaussian", "iqn"])
def test_risk_averse_student_with_any_cost_critic(critic):
    from torchrl_safe.objectives import make_cost_critic

    torch.manual_seed(0)
    actor = build_tanh_normal_actor(1, 1, -1.0, 1.0, (8,))
    q = build_state_action_critic(1, 1, (8,))
    cost_critic = make_cost_critic(critic, 1, 1, (8,))
    loss = DistillationLoss(actor, q, cost_critic, cost_limit=1.0, alpha=0.5, regularization="sagui", action_dim=1)
    td = toy_batch(16)
    td["next", "cost"] = torch.rand(16, 1)
    outs = []
    for scale in (1.0, 0.0):
        torch.manual_seed(1)
        b = td.clone()
        b["importance_ratio"] = torch.full((16, 1), scale)
        outs.append(loss(b))
    assert outs[0]["loss_cost"].item() > 0
    assert outs[1]["loss_cost"].item() == 0.0  # the ratios reach the cost critic's loss too
    total = sum(v for k, v in outs[0].items() if k.startswith("loss"))
    total.backward()
    assert all(p.grad is not None for p in actor.parameters())


def test_published_ratio_inside_the_squared_critic_error():
    loss = make_loss("sagui", ratio_in_square=True)
    td = toy_batch(32)
    outs = []
    for scale in (1.0, 0.5):
        torch.manual_seed(3)
        b = td.clone()
        b["importance_ratio"] = torch.full((32, 1), scale)
        outs.append(loss(b))
    for key in ("loss_qvalue", "loss_cost"):  # ((target - Q) * 0.5)^2 = 0.25 (target - Q)^2
        assert outs[1][key].item() == pytest.approx(0.25 * outs[0][key].item(), rel=1e-4), key
    assert outs[1]["loss_actor"].item() == pytest.approx(0.5 * outs[0]["loss_actor"].item(), rel=1e-4)


# -- the look-ahead switch's blocked proposals (proposal_cost_weight, not in the text) ---------------------------
def proposal_batch(n=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    td = toy_batch(n)
    td["observation"] = torch.randn(n, 1, generator=g)
    td["proposal"] = torch.rand(n, 1, generator=g) * 2 - 1
    td["lookahead_cost"] = 2.0 + torch.rand(n, 1, generator=g)
    td["intervened"] = torch.arange(n)[:, None] % 3 == 0
    return td


def test_blocked_proposal_term_is_the_hinge_below_the_guides_judgement():
    loss = make_loss("sagui", proposal_cost_weight=2.0)
    td = proposal_batch()
    out = loss(td.clone())
    with torch.no_grad():
        net = loss.cost_critic.cost_network
        value = net(TensorDict({"observation": td["observation"], "action": td["proposal"]}, [32]))["cost_value"]
        gap = (td["lookahead_cost"] - value).clamp_min(0.0)
        expected = (2.0 * 0.5 * td["intervened"].float() * gap.pow(2)).mean()
    assert expected > 0
    torch.testing.assert_close(out["loss_proposal_cost"], expected)
    # only the cost critic learns from it (the actor and the reward critics see no gradient)
    out["loss_proposal_cost"].backward()
    cost_grads = [p.grad for p in loss.cost_critic.cost_network_params.values(True, True)]
    assert any(g is not None and g.abs().sum() > 0 for g in cost_grads)
    for p in list(loss.actor_network_params.values(True, True)) + list(loss.qvalue_network_params.values(True, True)):
        assert p.grad is None or p.grad.abs().sum() == 0
    # nothing blocked: no term; weight 0: no term and none of its entries read
    none_blocked = td.clone()
    none_blocked["intervened"] = torch.zeros(32, 1, dtype=torch.bool)
    assert loss(none_blocked)["loss_proposal_cost"].item() == 0.0
    plain = make_loss("sagui")
    assert "loss_proposal_cost" not in plain(td.exclude("proposal", "lookahead_cost", "intervened")).keys()
    assert "proposal" in loss.in_keys and "proposal" not in plain.in_keys


def test_blocked_proposal_term_lifts_the_students_cost_value_to_the_judgement():
    loss = make_loss("sagui", proposal_cost_weight=1.0)
    opt = torch.optim.Adam(loss.cost_critic.parameters(), lr=1e-2)
    td = proposal_batch(n=30)
    blocked = td["intervened"][:, 0]
    net = loss.cost_critic.cost_network
    for _ in range(300):
        out = loss(td.clone())
        opt.zero_grad()
        out["loss_proposal_cost"].backward()
        opt.step()
    with torch.no_grad():
        value = net(TensorDict({"observation": td["observation"], "action": td["proposal"]}, [30]))["cost_value"]
    assert (value[blocked] >= 0.9 * td["lookahead_cost"][blocked]).all()


def test_blocked_proposal_term_names_what_it_lacks_and_refuses_bad_weights():
    loss = make_loss("sagui", proposal_cost_weight=1.0)
    with pytest.raises(KeyError, match="proposal"):
        loss(proposal_batch().exclude("proposal"))
    for bad in (-1.0, float("nan"), True, "1"):
        with pytest.raises(ValueError, match="proposal_cost_weight"):
            make_loss("sagui", proposal_cost_weight=bad)

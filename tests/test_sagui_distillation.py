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

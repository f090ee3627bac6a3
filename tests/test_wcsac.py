"""WCSACLoss over the three critics: same maths as a hand-written update, SAC-Lag at alpha = 1,
gradient isolation, target updates."""

import copy

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from benchmarks.update_speed import HandwrittenWCSAC, make_batch
from torchrl_safe.modules import build_state_action_critic, build_tanh_normal_actor
from torchrl_safe.objectives import FusedSoftUpdate, SACLagLoss, WCSACLoss, make_cost_critic
from torchrl_safe.training import build_optimizer

OBS, ACT, HID, B = 5, 2, (16, 16), 32
LOSS_KEYS = ("loss_actor", "loss_qvalue", "loss_cost", "loss_entropy", "loss_safety")


def make_loss(critic, alpha=0.3, seed=0, **critic_cfg):
    torch.manual_seed(seed)
    actor = build_tanh_normal_actor(OBS, ACT, -1.0, 1.0, HID)
    qnet = build_state_action_critic(OBS, ACT, HID)
    cost = make_cost_critic(critic, OBS, ACT, HID, gamma=0.99, **critic_cfg)
    return WCSACLoss(actor, qnet, cost, cost_limit=0.5, alpha=alpha, damping_scale=10.0, action_dim=ACT)


def batch(seed=1):
    td = make_batch(B, OBS, ACT, seed=seed)
    td["next", "terminated"][:4] = True
    return td


def run(loss, td, seed=7):
    torch.manual_seed(seed)
    out = loss(td)
    return out


def generic_twin(loss):
    """A copy of ``loss`` that takes the generic TensorDict path for actor, reward and cost critics."""
    other = copy.deepcopy(loss)
    other._fast_actor = None
    other._fast_q = None
    if hasattr(other.cost_critic, "_fn"):
        other.cost_critic._fn = None
    return other


@pytest.mark.parametrize("critic", ["expected", "gaussian", "iqn"])
def test_fast_path_equals_generic_tensordict_path(critic):
    loss = make_loss(critic)
    slow = generic_twin(loss)
    td = batch()
    fast_out, slow_out = run(loss, td), run(slow, td)
    for key in LOSS_KEYS:
        assert torch.allclose(fast_out[key], slow_out[key], rtol=1e-5, atol=1e-5), key
    sum(fast_out[k] for k in LOSS_KEYS).backward()
    sum(slow_out[k] for k in LOSS_KEYS).backward()
    for (name, p), q in zip(loss.named_parameters(), slow.parameters()):
        assert (p.grad is None) == (q.grad is None), name
        if p.grad is not None:
            assert torch.allclose(p.grad, q.grad, rtol=1e-4, atol=1e-5), name


@pytest.mark.parametrize("critic", ["expected", "gaussian", "iqn"])
def test_losses_and_gradients_equal_a_hand_written_update(critic):
    loss = make_loss(critic)
    twin = HandwrittenWCSAC(critic, OBS, ACT, HID, cost_limit=0.5, alpha=0.3, damping=10.0, embedding_dim=64)
    twin.load_from(loss)
    td = batch()
    out = run(loss, td)
    torch.manual_seed(7)
    ref = twin.update(td)  # computes the losses, then backward (grads kept) and one step
    for key in LOSS_KEYS:
        assert out[key].item() == pytest.approx(ref[key].item(), rel=1e-5, abs=1e-6), key
    sum(out[k] for k in LOSS_KEYS).backward()
    ours = [p.grad for p in loss.actor_network_params.values(True, True)]
    for g, p in zip(ours, twin.actor):
        assert torch.allclose(g, p.grad, rtol=1e-4, atol=1e-6)
    ours_c = [p.grad for p in loss.cost_critic.cost_network_params.values(True, True)]
    for g, p in zip(ours_c, [p for n in twin.c for p in n]):
        assert torch.allclose(g, p.grad, rtol=1e-4, atol=1e-6)
    assert loss.raw_safety_weight.grad.item() == pytest.approx(twin.raw_omega.grad.item(), rel=1e-5)


def test_gaussian_critic_at_alpha_one_is_exactly_sac_lag():
    gs = make_loss("gaussian", alpha=1.0)
    torch.manual_seed(0)
    lag = SACLagLoss(
        build_tanh_normal_actor(OBS, ACT, -1.0, 1.0, HID),
        build_state_action_critic(OBS, ACT, HID),
        build_state_action_critic(OBS, ACT, HID, out_key="cost_value"),
        cost_limit=0.5, damping_scale=10.0, action_dim=ACT,
    )
    with torch.no_grad():  # same actor, reward critics and (mean) cost critic everywhere
        for name in ("actor_network_params", "qvalue_network_params", "target_qvalue_network_params"):
            for dst, src in zip(getattr(lag, name).values(True, True), getattr(gs, name).values(True, True)):
                dst.copy_(src)
        for name in ("cost_network_params", "target_cost_network_params"):
            mean = [v for k, v in getattr(gs.cost_critic, name).items(True, True) if k[1] == "mean"]
            for dst, src in zip(getattr(lag.cost_critic, name).values(True, True), mean):
                dst.copy_(src)
    td = batch()
    a, b = run(gs, td), run(lag, td)
    for key in ("loss_actor", "loss_qvalue", "loss_entropy", "loss_safety", "risk"):
        assert torch.equal(a[key], b[key]), key
    a["loss_actor"].backward()
    b["loss_actor"].backward()
    for p, q in zip(gs.actor_network_params.values(True, True), lag.actor_network_params.values(True, True)):
        assert torch.equal(p.grad, q.grad)


def _groups(loss):
    return {
        "loss_actor": {id(p) for p in loss.actor_network_params.values(True, True)},
        "loss_qvalue": {id(p) for p in loss.qvalue_network_params.values(True, True)},
        "loss_cost": {id(p) for p in loss.cost_critic.cost_network_params.values(True, True)},
        "loss_entropy": {id(loss.raw_entropy_weight)},
        "loss_safety": {id(loss.raw_safety_weight)},
    }


@pytest.mark.parametrize("critic", ["expected", "gaussian", "iqn"])
def test_each_loss_reaches_only_its_own_parameters(critic):
    loss = make_loss(critic)
    groups = _groups(loss)
    out = run(loss, batch())
    params = list(loss.parameters())
    for key in LOSS_KEYS:
        grads = torch.autograd.grad(out[key], params, retain_graph=True, allow_unused=True)
        reached = {id(p) for p, g in zip(params, grads) if g is not None and g.abs().sum() > 0}
        assert reached, key
        assert reached <= groups[key], f"{key} leaks into other parameters"
    for name in ("target_qvalue_network_params", "target_cost_network_params"):
        for t in getattr(loss, name).values(True, True):
            assert not t.requires_grad


@pytest.mark.parametrize("updater_cls", [SoftUpdate, FusedSoftUpdate])
@pytest.mark.parametrize("critic", ["expected", "gaussian", "iqn"])
def test_soft_update_moves_every_target_including_the_cost_critic(critic, updater_cls):
    loss = make_loss(critic)
    updater = updater_cls(loss, tau=0.1)
    optim = build_optimizer(loss, 1e-2)
    before = {n: [t.clone() for t in getattr(loss, n).values(True, True)] for n in ("target_qvalue_network_params", "target_cost_network_params")}
    out = run(loss, batch())
    optim.zero_grad()
    sum(out[k] for k in LOSS_KEYS).backward()
    optim.step()
    updater.step()
    for name, old in before.items():
        source = getattr(loss, name[len("target_"):])
        for t, o, s in zip(getattr(loss, name).values(True, True), old, source.values(True, True)):
            assert torch.allclose(t, 0.9 * o + 0.1 * s.detach(), atol=1e-6), name
            assert not torch.equal(t, o), name
    # the critic's own attribute is the same object the loss mirrors
    assert loss.target_cost_network_params is loss.cost_critic.target_cost_network_params


def test_param_groups_scale_the_safety_learning_rate():
    loss = make_loss("iqn")
    loss.safety_lr_multiplier = 20.0
    groups = loss.param_groups(1e-3)
    assert groups[1]["params"] == [loss.raw_safety_weight] and groups[1]["lr"] == pytest.approx(0.02)
    assert all(p is not loss.raw_safety_weight for p in groups[0]["params"])


@pytest.mark.parametrize("alpha", [0.0, 1.2])
def test_bad_alpha_is_refused(alpha):
    with pytest.raises(ValueError, match="alpha"):
        make_loss("gaussian", alpha=alpha)


@pytest.mark.parametrize("critic", ["gaussian", "iqn"])
def test_loaded_weights_are_used_after_load_state_dict(critic):
    a, b = make_loss(critic, seed=0), make_loss(critic, seed=1)
    td = batch()
    run(a, td)  # the tensor-level path has now seen a's parameters
    a.load_state_dict(b.state_dict())
    out_a, out_b = run(a, td), run(b, td)
    for key in LOSS_KEYS:
        assert torch.allclose(out_a[key], out_b[key]), key


def test_fused_updates_equal_the_stock_optimizer_and_soft_update():
    """The recipes' fused Adam and one-call Polyak averaging give the stock numbers, also after
    the parameters were replaced (``load_state_dict`` into a fresh loss, then a new updater)."""
    fused, stock = make_loss("iqn"), make_loss("iqn")
    stock.load_state_dict(fused.state_dict())
    f_opt, s_opt = build_optimizer(fused, 1e-2), torch.optim.Adam(stock.param_groups(1e-2))
    f_upd, s_upd = FusedSoftUpdate(fused, tau=0.2), SoftUpdate(stock, tau=0.2)
    assert any(g.get("fused") for g in f_opt.param_groups)
    for step in range(3):
        for loss, opt, upd in ((fused, f_opt, f_upd), (stock, s_opt, s_upd)):
            out = run(loss, batch(seed=step), seed=step)
            opt.zero_grad()
            sum(out[k] for k in LOSS_KEYS).backward()
            opt.step()
            upd.step()
    a, b = fused.state_dict(), stock.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        assert torch.allclose(a[key].float(), b[key].float(), atol=1e-5), key


def test_collection_sampler_draws_like_the_actor_and_follows_its_updates():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_safe.modules import TanhNormalSampler, collection_policy

    torch.manual_seed(0)
    actor = build_tanh_normal_actor(3, 2, torch.tensor([0.0, -2.0]), torch.tensor([1.0, 2.0]), (16, 16))
    sampler = collection_policy(actor)
    assert isinstance(sampler, TanhNormalSampler) and sampler.out_keys == ["action"]
    obs = TensorDict({"observation": torch.randn(1, 3).expand(20000, 3)}, [20000])
    with set_exploration_type(ExplorationType.RANDOM):
        ref = actor(obs.copy())["action"].detach()
        out = sampler(obs.copy())
    assert set(out.keys()) == {"observation", "action"}
    a = out["action"]
    assert (a[:, 0] >= 0).all() and (a[:, 0] <= 1).all() and (a[:, 1].abs() <= 2).all()
    for q in (0.1, 0.5, 0.9):
        assert torch.allclose(a.quantile(q, dim=0), ref.quantile(q, dim=0), atol=0.05), q
    with torch.no_grad():  # an optimizer step on the actor reaches the sampler
        for p in actor.parameters():
            p.add_(0.5)
    with set_exploration_type(ExplorationType.RANDOM):
        moved_ref = actor(obs.copy())["action"].detach()
        moved = sampler(obs.copy())["action"]
    assert torch.allclose(moved.median(0).values, moved_ref.median(0).values, atol=0.05)
    assert not torch.allclose(moved.median(0).values, a.median(0).values, atol=0.05)
    with set_exploration_type(ExplorationType.DETERMINISTIC):  # other modes: the actor itself
        one = TensorDict({"observation": torch.randn(4, 3)}, [4])
        assert torch.equal(sampler(one.copy())["action"], actor(one.copy())["action"])
    assert collection_policy(qnet := build_state_action_critic(3, 2, (8,))) is qnet

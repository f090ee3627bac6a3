"""CEMLoss / MEPOLLoss against torchrl's loss contract (set_keys, shapes, reductions, estimators, plain actors)."""

import pytest
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ValueEstimators
from torchrl.objectives.value.functional import generalized_advantage_estimate

from torchrl_safe.envs import make_env
from torchrl_safe.modules import build_gaussian_actor
from torchrl_safe.objectives import CEMLoss, KNNTrustRegion, MEPOLLoss

torch.set_num_threads(1)

N, T = 4, 30


def _vnet(out_key="cost_value", in_key="observation"):
    torch.manual_seed(1)  # the same weights whatever the keys
    return ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]), in_keys=[in_key], out_keys=[out_key])


def _plain_actor():
    """A torchrl ProbabilisticActor with a TanhNormal head, as in torchrl's tutorials."""
    net = torch.nn.Sequential(MLP(in_features=2, out_features=4, num_cells=[16]), NormalParamExtractor())
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=TanhNormal,
                              distribution_kwargs={"low": -1.0, "high": 1.0}, return_log_prob=True)


def _data(seed=0, actor=None):
    torch.manual_seed(seed)
    env = make_env("basicnav", batch_size=N, seed=seed, max_episode_steps=T, start_center=(-0.2, -0.2))
    actor = actor or build_gaussian_actor(2, 2, (16, 16))
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        td = env.rollout(T, actor, break_when_any_done=False)
    return actor, td


def _loss(actor, vnet=None, **kw):
    vnet = vnet or _vnet()
    return CEMLoss(actor, vnet, k=4, cost_limit=1.0, initial_safety_weight=2.0, **kw)


RENAMED = dict(action="act", sample_log_prob="blp", particle=("next", "pos"), cost=("next", "c"),
               done=("next", "d"), terminated=("next", "term"), cost_value="cv", cost_advantage="adv",
               cost_value_target="tgt", knn_index="ki", knn_volume="kv")


def _rename(td):
    td = td.clone()
    td.rename_key_("action", "act")
    td.rename_key_(("next", "observation"), ("next", "pos"))
    td.set(("next", "observation"), td.get(("next", "pos")))  # the value network still reads observation
    td.rename_key_(("next", "cost"), ("next", "c"))
    td.rename_key_(("next", "done"), ("next", "d"))
    td.rename_key_(("next", "terminated"), ("next", "term"))
    td.exclude("action_log_prob", inplace=True)
    return td


def _grads(loss, out):
    loss.zero_grad()
    (out["loss_entropy"] + out["loss_cost"]).backward()
    return [p.grad.clone() for p in loss.actor.parameters()]


def test_set_keys_with_every_key_renamed_gives_the_default_result():
    actor, td = _data()
    base = _loss(actor)
    a = base.prepare(td.clone())
    # make the batch off-policy so that ratios, weights and gradients are not trivial
    a.set("action_log_prob", a["action_log_prob"] - 0.05 * torch.randn(N, T))
    out_a = base(a)
    ga = _grads(base, out_a)

    renamed = _loss(actor, _vnet(out_key="cv"))
    renamed.set_keys(**RENAMED)
    b = renamed.prepare(_rename(td))
    assert "cv" not in b.keys() and "cost_value" not in b.keys()
    for key_a, key_b in (("cost_advantage", "adv"), ("cost_value_target", "tgt"), ("knn_index", "ki"),
                         ("knn_volume", "kv")):
        assert torch.allclose(a[key_a], b[key_b]), key_a
    b.set("blp", a["action_log_prob"])  # the same off-policy behaviour log-probs
    out_b = renamed(b)
    for key in ("loss_entropy", "loss_cost", "entropy", "kl", "cost_surrogate"):
        assert torch.allclose(out_a[key], out_b[key]), key
    for g1, g2 in zip(ga, _grads(renamed, out_b)):
        assert torch.allclose(g1, g2)
    assert out_a["kl"] > 0 and out_a["cost_surrogate"] != 0
    assert set(renamed.in_keys) >= {"act", "blp", ("next", "pos"), ("next", "d"), "ki", "kv", "adv"}


def test_set_keys_refuses_a_cost_outside_next():
    loss = _loss(build_gaussian_actor(2, 2, (8,)))
    with pytest.raises(ValueError, match="cost key 'my_cost' is not allowed: it must be an entry of the step's 'next'"):
        loss.set_keys(cost="my_cost")


def test_default_value_estimator_is_torchrl_gae_with_the_loss_gamma_and_lambda():
    actor, td = _data()
    loss = _loss(actor, gamma=0.9, lmbda=0.8)
    loss.prepare(td)
    vnet = loss.cost_value_network
    with torch.no_grad():
        v = vnet(td.select("observation").clone())["cost_value"]
        v_next = vnet(td["next"].select("observation").clone())["cost_value"]
    adv, target = generalized_advantage_estimate(0.9, 0.8, v, v_next, td["next", "cost"], td["next", "done"],
                                                 td["next", "terminated"], time_dim=-2)
    assert torch.allclose(td["cost_advantage"], adv, atol=1e-6)
    assert torch.allclose(td["cost_value_target"], target, atol=1e-6)
    assert type(loss.value_estimator).__name__ == "GAE"
    assert "cost_value" not in td.keys()  # the estimator's scratch values stay out of the batch


def test_make_value_estimator_td0_and_mepol_refusal():
    actor, td = _data()
    loss = _loss(actor, gamma=0.9)
    loss.make_value_estimator(ValueEstimators.TD0)
    loss.prepare(td)
    vnet = loss.cost_value_network
    with torch.no_grad():
        v = vnet(td.select("observation").clone())["cost_value"]
        v_next = vnet(td["next"].select("observation").clone())["cost_value"]
    target = td["next", "cost"] + 0.9 * v_next * (~td["next", "terminated"]).float()
    assert torch.allclose(td["cost_value_target"], target, atol=1e-6)
    assert torch.allclose(td["cost_advantage"], target - v, atol=1e-6)
    with pytest.raises(NotImplementedError, match="VTrace is not supported"):
        loss.make_value_estimator(ValueEstimators.VTrace)
    with pytest.raises(RuntimeError, match="no cost value network, so no value estimator"):
        MEPOLLoss(actor, k=4).make_value_estimator()


def test_batch_must_be_trajectories_and_says_why():
    actor, td = _data()
    loss = _loss(actor)
    with pytest.raises(ValueError, match=r"batch shape \[n_traj, T\].*got batch_size=\(120,\).*importance weights"):
        loss.prepare(td.reshape(-1))
    with pytest.raises(ValueError, match="got batch_size=\\(1, 4, 30\\)"):
        loss.prepare(td.unsqueeze(0))
    assert td.names == [None, "time"]  # as env.rollout names it
    with pytest.raises(ValueError, match="time dimension is first"):
        loss.prepare(td.transpose(0, 1).contiguous())


def test_missing_keys_are_named():
    actor, td = _data()
    loss = _loss(actor)
    with pytest.raises(KeyError, match=r"no \('next', 'cost'\) \(the per-step cost\)"):
        loss.prepare(td.exclude(("next", "cost")))
    with pytest.raises(KeyError, match="no 'action' \\(the action taken\\)"):
        loss.prepare(td.exclude("action"))
    with pytest.raises(KeyError, match="no 'knn_index'.*prepare"):
        loss(td)
    prepared = loss.prepare(td.clone())
    with pytest.raises(KeyError, match="no 'cost_advantage'.*prepare"):
        loss(prepared.exclude("cost_advantage"))


def test_cost_dtype_and_shape_are_checked():
    actor, td = _data()
    loss = _loss(actor)
    wrapper_like = td.clone()
    wrapper_like.set(("next", "cost"), td["next", "cost"].squeeze(-1).double())  # SafetyGymnasiumWrapper's cost
    with pytest.raises(TypeError, match=r"is torch.float64 of shape \(4, 30\); expected torch.float32.*Adapter"):
        loss.prepare(wrapper_like)
    two = td.clone()
    two.set(("next", "cost"), td["next", "cost"].expand(N, T, 2).clone())
    with pytest.raises(ValueError, match=r"shape \(4, 30, 2\); expected \[n_traj, T, 1\].*one constraint"):
        loss.prepare(two)


def test_reductions():
    actor, td = _data()
    outs = {}
    for reduction in ("mean", "sum", "none"):
        loss = _loss(actor, reduction=reduction)
        outs[reduction] = loss(loss.prepare(td.clone()))
    assert outs["none"]["loss_cost"].shape == (N, T)
    assert torch.allclose(outs["none"]["loss_cost"].mean(), outs["mean"]["loss_cost"])
    assert torch.allclose(outs["none"]["loss_cost"].sum(), outs["sum"]["loss_cost"])
    assert outs["none"]["loss_entropy"].shape == () and torch.equal(outs["none"]["loss_entropy"],
                                                                     outs["mean"]["loss_entropy"])
    with pytest.raises(ValueError, match="reduction='max' is not allowed"):
        _loss(actor, reduction="max")
    with pytest.raises(ValueError, match="KNNTrustRegion needs a loss with reduction='mean'"):
        KNNTrustRegion(_loss(actor, reduction="sum"), torch.optim.Adam(actor.parameters()), kl_threshold=0.1)


def test_plain_torchrl_actor_trains_within_the_trust_region():
    actor, td = _data(actor=_plain_actor())
    loss = _loss(actor)
    opt = torch.optim.Adam(loss.cost_value_network.parameters(), lr=1e-2)
    loss.fit_cost_value(td, opt, steps=3, batch_size=64)
    loss.prepare(td)
    out = loss(td)
    assert out["kl"].item() == pytest.approx(0.0, abs=1e-6)
    assert torch.isfinite(out["loss_entropy"]) and torch.isfinite(out["loss_cost"])
    before = [p.detach().clone() for p in actor.parameters()]
    info = KNNTrustRegion(loss, torch.optim.Adam(actor.parameters(), lr=1e-2), kl_threshold=0.5).step(td)
    assert info["kept_steps"] > 0 and loss.kl(td).item() <= 0.5
    assert any(not torch.equal(a, b) for a, b in zip(before, actor.parameters()))


def test_state_dict_round_trip():
    actor, td = _data()
    loss = _loss(actor)
    loss.update_safety_weight(5.0)
    loss.prepare(td.clone())  # builds the value estimator too (its gamma/lmbda buffers are in the state)
    state = loss.state_dict()
    n_params = sum(1 for _ in loss.parameters())
    params = [k for k in state if k != "safety_weight" and not k.startswith("_value_estimator.")]
    assert len(params) == n_params  # every network tensor once (the estimator holds V^c unregistered)
    torch.manual_seed(123)
    other = CEMLoss(build_gaussian_actor(2, 2, (16, 16)), _vnet(), k=4, cost_limit=1.0)
    other.load_state_dict(state)
    assert other.safety_weight == loss.safety_weight
    a, b = loss(loss.prepare(td.clone())), other(other.prepare(td.clone()))
    for key in loss.out_keys:
        assert torch.allclose(a[key], b[key]), key


def test_tensordict_free_call_and_out_keys():
    actor, td = _data()
    loss = _loss(actor)
    td = loss.prepare(td)
    out = loss(td)
    assert loss.out_keys == ["loss_entropy", "loss_cost", "entropy", "kl", "safety_weight", "cost_surrogate"]
    assert set(out.keys()) == set(loss.out_keys)
    kwargs = {"_".join(k) if isinstance(k, tuple) else k: td.get(k) for k in loss.in_keys}
    values = loss(**kwargs)
    assert len(values) == len(loss.out_keys)
    for key, v in zip(loss.out_keys, values):
        assert torch.allclose(v, out[key]), key
    loss.select_out_keys("loss_entropy", "kl")
    assert set(loss(td).keys()) == {"loss_entropy", "kl"}
    mepol = MEPOLLoss(actor, k=4)
    assert "loss_cost" not in mepol.out_keys and "cost_advantage" not in mepol.in_keys
    assert set(mepol(mepol.prepare(td.clone())).keys()) == set(mepol.out_keys)


def test_trainer_reads_the_loss_keys():
    from torchrl.envs import RenameTransform, TransformedEnv

    from torchrl_safe.exploration import CEMTrainer

    torch.manual_seed(0)
    env = TransformedEnv(make_env("basicnav", batch_size=N, seed=0, max_episode_steps=T),
                         RenameTransform(["cost"], ["c"], create_copy=False))
    actor = build_gaussian_actor(2, 2, (16,))
    loss = _loss(actor)
    loss.set_keys(cost=("next", "c"))
    trainer = CEMTrainer(env, actor, loss, KNNTrustRegion(loss, torch.optim.Adam(actor.parameters(), 1e-3), 0.5),
                         horizon=T, value_optimizer=torch.optim.Adam(loss.cost_value_network.parameters()),
                         value_steps=2, progress=False)
    m = trainer.run_epoch()
    assert m["episode_cost"] >= 0 and m["kept_steps"] >= 0


def test_double_precision_loss_on_a_double_batch():
    actor, td = _data()
    loss = _loss(actor)
    ref = loss(loss.prepare(td.clone()))
    loss.double()
    td64 = td.apply(lambda x: x.double() if x.is_floating_point() else x)
    out = loss(loss.prepare(td64))
    assert out["loss_cost"].dtype == torch.float64
    assert torch.allclose(out["loss_entropy"].float(), ref["loss_entropy"], atol=1e-4)
    assert torch.allclose(out["loss_cost"].float(), ref["loss_cost"], atol=1e-4)
    with pytest.raises(TypeError, match="is torch.float32 .* expected torch.float64"):
        loss.prepare(td.clone())  # a float32 cost for a float64 critic is named, not silently cast

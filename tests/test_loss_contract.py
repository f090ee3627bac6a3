"""The torchrl ``SACLoss`` contract for WCSACLoss / SACLagLoss / DistillationLoss and the three cost critics.

Modelled on torchrl's ``test/objectives/test_sac.py`` and ``test_tqc.py``: ``set_keys`` with every key renamed
gives the default-key result, any leading batch shape gives the flattened result, padding masks,
``priority_weight``, ``td_error``, reductions, input checks, state dicts, plain torchrl networks and target updates.
"""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, ValueOperator

from torchrl_safe.modules import (
    build_gaussian_cost_critic,
    build_quantile_cost_critic,
    build_state_action_critic,
    build_tanh_normal_actor,
)
from torchrl_safe.objectives import (
    DistillationLoss,
    ExpectedCostLoss,
    GaussianCostLoss,
    QuantileCostLoss,
    WCSACLoss,
)

OBS, ACT, HID, B = 4, 2, (16, 16), 12
CRITICS = ("expected", "gaussian", "iqn")
LOSSES = ("loss_actor", "loss_qvalue", "loss_cost", "loss_entropy", "loss_safety")

DEFAULT = dict(observation="observation", action="action", reward="reward", terminated="terminated", done="done",
               cost="cost", sample_weight="sample_weight", priority_weight="priority_weight", priority="td_error",
               guide_log_prob="guide_log_prob")
RENAMED = dict(observation="obs", action="act", reward="rew", terminated="term", done="dn", cost="c",
               sample_weight="w", priority_weight="pw", priority="prio", guide_log_prob="glp")


def make_critic(kind, keys=DEFAULT, M=1, **kwargs):
    obs, act = keys["observation"], keys["action"]
    if kind == "expected":
        net = build_state_action_critic(OBS, ACT, HID, out_features=M, in_keys=(obs, act), out_key="cost_value")
        return ExpectedCostLoss(net, **kwargs)
    if kind == "gaussian":
        return GaussianCostLoss(build_gaussian_cost_critic(OBS, ACT, HID, M, in_keys=(obs, act)), **kwargs)
    net = build_quantile_cost_critic(OBS, ACT, HID, embedding_dim=8, num_constraints=M,
                                     in_keys=(obs, act, "quantile_fractions"))
    kwargs.setdefault("num_quantiles", 4)
    kwargs.setdefault("num_target_quantiles", 5)
    kwargs.setdefault("num_cvar_quantiles", 3)
    return QuantileCostLoss(net, **kwargs)


def make_loss(kind="expected", keys=DEFAULT, seed=0, cls=WCSACLoss, M=1, cost_limit=0.3, **kwargs):
    torch.manual_seed(seed)
    actor = build_tanh_normal_actor(OBS, ACT, -1.0, 1.0, HID, in_key=keys["observation"], action_key=keys["action"])
    qnet = build_state_action_critic(OBS, ACT, HID, in_keys=(keys["observation"], keys["action"]))
    critic = make_critic(kind, keys, M=M)
    kwargs.setdefault("alpha", 0.5 if kind != "expected" else 1.0)
    loss = cls(actor, qnet, critic, cost_limit=cost_limit, damping_scale=1.0, **kwargs)
    if keys is not DEFAULT:
        names = set(loss.tensor_keys.__dataclass_fields__)
        loss.set_keys(**{k: v for k, v in keys.items() if k in names})
    return loss


def make_data(batch=(B,), keys=DEFAULT, seed=1, M=1, weights=True):
    g = torch.Generator().manual_seed(seed)
    obs, act = keys["observation"], keys["action"]

    def r(*s):
        return torch.randn(*batch, *s, generator=g)

    td = TensorDict(
        {
            obs: r(OBS),
            act: torch.rand(*batch, ACT, generator=g) * 2 - 1,
            "next": {
                obs: r(OBS),
                keys["reward"]: r(1),
                keys["cost"]: torch.rand(*batch, M, generator=g),
                keys["terminated"]: torch.rand(*batch, 1, generator=g) < 0.2,
                keys["done"]: torch.rand(*batch, 1, generator=g) < 0.3,
            },
        },
        list(batch),
    )
    td[keys["guide_log_prob"]] = r(1)
    if weights:
        td[keys["sample_weight"]] = torch.rand(*batch, 1, generator=g) + 0.5
    return td


def run(loss, td, seed=7):
    torch.manual_seed(seed)
    return loss(td)


def assert_same(a, b, keys=LOSSES, atol=1e-6):
    for key in keys:
        assert torch.allclose(a[key], b[key], rtol=1e-5, atol=atol), (key, a[key], b[key])


# -- 1. set_keys reaches every sub-loss and network ------------------------------------------------------
@pytest.mark.parametrize("kind", CRITICS)
@pytest.mark.parametrize("cls", [WCSACLoss, DistillationLoss])
def test_set_keys_every_key_renamed_equals_default(kind, cls):
    ref_loss, new_loss = make_loss(kind, cls=cls), make_loss(kind, RENAMED, cls=cls)
    ref_td, new_td = make_data(), make_data(keys=RENAMED)
    if cls is DistillationLoss:  # its sample weight is the importance ratio
        ref_td["importance_ratio"] = ref_td["sample_weight"]
        ref_td["priority_weight"] = new_td["pw"] = torch.rand(B, generator=torch.Generator().manual_seed(3)) + 0.5
    ref, new = run(ref_loss, ref_td), run(new_loss, new_td)
    assert_same(ref, new)
    assert torch.equal(ref_td["td_error"], new_td["prio"])
    # and the constraint still acts on the actor under the renamed keys (the 1.3844 vs 1.3844)
    grads = []
    for omega in (0.5, 1000.0):
        with torch.no_grad():
            new_loss.raw_safety_weight.fill_(omega)
        new_loss.zero_grad()
        run(new_loss, new_td)["loss_actor"].backward()
        grads.append(torch.cat([p.grad.flatten() for p in new_loss.actor_network_params.values(True, True)]))
    assert not torch.allclose(grads[0], grads[1])


@pytest.mark.parametrize("kind", CRITICS)
def test_set_keys_reaches_a_standalone_cost_critic(kind):
    torch.manual_seed(0)
    ref = make_critic(kind)
    torch.manual_seed(0)
    new = make_critic(kind, RENAMED)
    new.set_keys(action="act", cost="c", terminated="term", sample_weight="w")
    ref_td, new_td = make_data(), make_data(keys=RENAMED)
    ref_td["next", "action"] = ref_td["action"]
    new_td["next", "act"] = new_td["act"]
    assert_same(run(ref, ref_td), run(new, new_td), keys=("loss_cost",))


def test_a_critic_not_reading_the_action_key_is_refused():
    loss = make_loss("expected")
    loss.set_keys(action="act")  # the networks still read "action"
    with pytest.raises((KeyError, ValueError), match="act"):
        loss(make_data())


# -- 2. any leading batch shape ----------------------------------------------------------------------------
@pytest.mark.parametrize("kind", CRITICS)
@pytest.mark.parametrize("shape", [(3, 4), (2, 6), (2, 3, 2), (12, 1)])
@pytest.mark.parametrize("cls", [WCSACLoss, DistillationLoss])
def test_batch_shapes_equal_the_flattened_batch(kind, shape, cls):
    loss = make_loss(kind, cls=cls)
    flat = make_data()
    flat["importance_ratio"] = flat["sample_weight"]
    nd = flat.reshape(*shape)
    out_flat, out_nd = run(loss, flat), run(loss, nd)
    assert_same(out_flat, out_nd)
    assert nd["td_error"].shape == torch.Size(shape)
    assert torch.allclose(nd["td_error"].reshape(-1), flat["td_error"])


@pytest.mark.parametrize("kind", CRITICS)
def test_cost_critic_alone_takes_any_batch_shape(kind):
    torch.manual_seed(0)
    critic = make_critic(kind)
    flat = make_data()
    flat["next", "action"] = flat["action"]
    assert_same(run(critic, flat), run(critic, flat.reshape(3, 4)), keys=("loss_cost",))


def test_functional_ensemble_is_not_confused_by_a_leading_batch_dim():
    from torchrl_safe.modules.functional import functional_network

    torch.manual_seed(0)
    net = build_state_action_critic(OBS, ACT, HID)
    fn = functional_network(net)
    params = TensorDict.from_module(net).expand(2).clone()  # an ensemble of 2
    params["module", "0", "weight"][1] += 1.0
    obs, act = torch.randn(2, 5, OBS), torch.randn(2, 5, ACT)  # leading batch dim == ensemble size
    out = fn(fn.params(params), obs, act)
    assert out.shape == (2, 2, 5, 1)
    for e in range(2):
        with params[e].to_module(net):
            ref = net(TensorDict({"observation": obs, "action": act}, [2, 5]))["state_action_value"]
        assert torch.allclose(out[e], ref, atol=1e-6)


# -- 3. inputs are checked where they enter -------------------------------------------------------------
@pytest.mark.parametrize("kind", CRITICS)
def test_a_safety_gymnasium_cost_is_refused_with_a_pointer_to_the_adapter(kind):
    loss = make_loss(kind)
    td = make_data()
    td["next", "cost"] = td["next", "cost"].squeeze(-1).double()
    with pytest.raises(ValueError, match="SafetyGymnasiumCostAdapter"):
        loss(td)


@pytest.mark.parametrize("kind", CRITICS)
def test_a_cost_with_too_many_constraints_is_refused(kind):
    loss = make_loss(kind)
    with pytest.raises(ValueError, match=r"\(12, 2\).*\[\*B, 1\]|\[\*B, 1\].*\(12, 2\)"):
        loss(make_data(M=2))


@pytest.mark.parametrize("kind", CRITICS)
def test_a_cost_limit_of_the_wrong_length_is_refused(kind):
    with pytest.raises(ValueError, match="cost_limit"):
        make_loss(kind, M=1, cost_limit=[0.1, 0.2])


@pytest.mark.parametrize("kind", CRITICS)
def test_a_scalar_cost_limit_gives_one_safety_weight_per_constraint(kind):
    loss = make_loss(kind, M=2, cost_limit=0.3)
    assert loss.cost_limit.shape == (2,) and loss.safety_weight.shape == (2,)
    out = run(loss, make_data(M=2))
    assert torch.isfinite(out["loss_safety"])


@pytest.mark.parametrize("key", [("next", "cost"), ("next", "reward"), ("next", "terminated"), "action",
                                 ("next", "observation")])
def test_a_missing_key_is_named(key):
    loss = make_loss("gaussian")
    td = make_data()
    del td[key]
    with pytest.raises(KeyError, match=key[-1] if isinstance(key, tuple) else key):
        loss(td)


# -- 4. torchrl 0.15 conventions: masks, priority weights, td_error, reductions ----------------------------
@pytest.mark.parametrize("kind", CRITICS)
@pytest.mark.parametrize("cls", [WCSACLoss, DistillationLoss])
def test_collector_mask_excludes_padding(kind, cls):
    loss = make_loss(kind, cls=cls)
    td = make_data()
    td["importance_ratio"] = td["sample_weight"]
    mask = torch.ones(B, 1, dtype=torch.bool)
    mask[-4:] = False
    padded = td.clone()
    padded["next", "reward"][-4:] = 1e9
    padded["observation"][-4:] = 1e4
    padded["next", "cost"][-4:] = 1e6
    padded["guide_log_prob"][-4:] = -1e9
    padded["collector", "mask"] = mask
    keys = LOSSES + (("kl_weight", "guide_log_prob", "importance_ratio") if cls is DistillationLoss else ())
    assert_same(run(loss, td[:-4]), run(loss, padded), keys=keys)
    assert padded["td_error"].shape == (B,) and (padded["td_error"][-4:] == 0).all()


@pytest.mark.parametrize("kind", CRITICS)
def test_priority_weight_is_read_like_sacloss(kind):
    loss = make_loss(kind)
    td = make_data()
    per_sample = run(make_loss(kind, reduction="none"), td.clone())
    td["priority_weight"] = w = torch.rand(B) + 0.1
    out = run(loss, td)
    for key in ("loss_actor", "loss_qvalue", "loss_cost"):
        assert torch.allclose(out[key], (per_sample[key] * w).sum() / w.sum(), rtol=1e-5), key
    loss.use_prioritized_weights = False
    plain = run(loss, td)
    assert torch.allclose(plain["loss_qvalue"], per_sample["loss_qvalue"].mean(), rtol=1e-5)


@pytest.mark.parametrize("kind", CRITICS)
def test_td_error_is_written_for_prioritized_replay(kind):
    loss = make_loss(kind)
    td = make_data()
    run(loss, td)
    assert td["td_error"].shape == (B,)
    assert (td["td_error"] >= 0).all() and td["td_error"].max() > 0
    assert not td["td_error"].requires_grad


@pytest.mark.parametrize("kind", CRITICS)
def test_reductions(kind):
    td = make_data()
    mean, total, none = (run(make_loss(kind, reduction=r), td.clone()) for r in ("mean", "sum", "none"))
    assert none.batch_size == (B,)
    for key in LOSSES:
        assert none[key].shape == (B,), key
        assert torch.allclose(mean[key], none[key].mean(), rtol=1e-5, atol=1e-6), key
        assert torch.allclose(total[key], none[key].sum(), rtol=1e-5, atol=1e-6), key
    with pytest.raises(ValueError, match="reduction"):
        make_loss(kind, reduction="max")


def test_sac_lag_loss_is_wcsac_with_the_expected_critic_on_nd_batches():
    from torchrl_safe.objectives import SACLagLoss

    torch.manual_seed(0)
    actor = build_tanh_normal_actor(OBS, ACT, -1.0, 1.0, HID)
    qnet = build_state_action_critic(OBS, ACT, HID)
    cnet = build_state_action_critic(OBS, ACT, HID, out_key="cost_value")
    loss = SACLagLoss(actor, qnet, cnet, cost_limit=0.3)
    flat = make_data()
    assert_same(run(loss, flat), run(loss, flat.reshape(4, 3)))


def test_reduction_none_keeps_the_batch_shape():
    out = run(make_loss("iqn", reduction="none"), make_data().reshape(3, 4))
    assert out.batch_size == (3, 4) and out["loss_cost"].shape == (3, 4)


class _CatNet(nn.Module):
    """A user's own cost network (not a library-structured MLP): its width cannot be read by the loss."""

    def __init__(self, out):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(OBS + ACT, 8), nn.ReLU(), nn.Linear(8, out))

    def forward(self, observation, action):
        return self.net(torch.cat([observation, action], -1))


def test_a_float_cost_limit_with_a_network_of_unknown_width_says_to_give_m_entries():
    """A float limit means "the same for each constraint" only where the critic's M is known at
    construction; for a user's network it is one constraint, and the error must say so (not "or a float")."""
    base = make_loss("expected", M=2)
    cnet = TensorDictModule(_CatNet(2), in_keys=["observation", "action"], out_keys=["cost_value"])
    critic = ExpectedCostLoss(cnet)
    assert critic.num_constraints is None
    loss = WCSACLoss(base.actor_network, ValueOperator(MLP(in_features=OBS + ACT, out_features=1, num_cells=[8]),
                                                       in_keys=["observation", "action"]), critic, cost_limit=0.3)
    with pytest.raises(ValueError, match=r"predicts 2 constraint\(s\).*cost_limit=\[0\.3, 0\.3\]") as err:
        loss(make_data(M=2))
    assert "or a float" not in str(err.value)
    # with the 2 entries it asks for, the same loss trains
    loss = WCSACLoss(base.actor_network, ValueOperator(MLP(in_features=OBS + ACT, out_features=1, num_cells=[8]),
                                                       in_keys=["observation", "action"]), critic,
                     cost_limit=[0.3, 0.3])
    assert loss.safety_weight.shape == (2,) and torch.isfinite(loss(make_data(M=2))["loss_safety"])

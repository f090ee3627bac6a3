"""The rest of the SACLoss API on WCSACLoss and the cost critics: keyword call, in/out keys, value
estimators, vmap switches, stateful nets, dtype, state dicts, target entropy, plain torchrl networks,
target updates (the README snippets run in tests/test_readme.py)."""

import copy

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SoftUpdate
from torchrl.objectives.utils import ValueEstimators

from tests.test_loss_contract import ACT, B, CRITICS, HID, LOSSES, OBS, RENAMED, make_critic, make_data, make_loss, run
from torchrl_safe.modules import QuantileCostNetwork
from torchrl_safe.modules.functional import functional_network, functional_tanh_normal_actor
from torchrl_safe.objectives import FusedSoftUpdate, QuantileCostLoss, WCSACLoss


def test_keyword_call_equals_the_tensordict_call():
    loss = make_loss("gaussian")
    td = make_data(weights=False)
    ref = run(loss, td.clone())
    kwargs = {"_".join(k) if isinstance(k, tuple) else k: td.get(k) for k in loss.in_keys}
    assert {"observation", "action", "next_observation", "next_reward", "next_terminated", "next_done",
            "next_cost"} <= set(kwargs)
    torch.manual_seed(7)
    values = loss(**kwargs)
    assert isinstance(values, tuple) and len(values) == len(loss.out_keys)
    for key, value in zip(loss.out_keys, values):
        assert torch.allclose(value, ref[key]), key


def test_in_keys_follow_set_keys_and_select_out_keys_filters():
    loss = make_loss("iqn", RENAMED)
    assert {"act", "obs", ("next", "obs"), ("next", "rew"), ("next", "term"), ("next", "dn"), ("next", "c")} \
        <= set(loss.in_keys)
    assert "quantile_fractions" not in loss.in_keys and "action" not in loss.in_keys
    assert set(LOSSES) <= set(loss.out_keys)
    loss.select_out_keys("loss_actor", "loss_cost")
    out = run(loss, make_data(keys=RENAMED))
    assert set(out.keys()) == {"loss_actor", "loss_cost"}


def test_make_value_estimator_td0_only():
    loss = make_loss("expected")
    assert loss.make_value_estimator(ValueEstimators.TD0, gamma=0.9) is loss and loss.gamma == 0.9
    with pytest.raises(NotImplementedError, match="TD\\(0\\)"):
        loss.make_value_estimator(ValueEstimators.TDLambda)


def _generic_qvalue(keys=("observation", "action")):
    class Q(nn.Module):  # not a plain MLP: the loss must take the TensorDict path
        def __init__(self):
            super().__init__()
            self.net = MLP(in_features=OBS + ACT, out_features=1, num_cells=list(HID))

        def forward(self, obs, act):
            return self.net(torch.cat([obs, act], -1))

    return ValueOperator(Q(), in_keys=list(keys))


def test_deactivate_vmap_and_vmap_randomness_give_the_same_losses():
    torch.manual_seed(0)
    actor = functional_actor_free()
    q = _generic_qvalue()
    critic = make_critic("expected")
    losses = []
    for d in (False, True):
        torch.manual_seed(1)  # convert_to_functional re-draws the expanded reward critics
        losses.append(WCSACLoss(copy.deepcopy(actor), copy.deepcopy(q), copy.deepcopy(critic), 0.3, deactivate_vmap=d))
    assert losses[0]._fast_q is None
    td = make_data()
    a, b = run(losses[0], td), run(losses[1], td)
    for key in LOSSES:
        assert torch.allclose(a[key], b[key], atol=1e-6), key
    losses[0].set_vmap_randomness("same")
    assert torch.allclose(run(losses[0], td)["loss_qvalue"], a["loss_qvalue"])
    with pytest.raises(ValueError):
        losses[0].set_vmap_randomness("sometimes")


def functional_actor_free():
    """A plain torchrl actor: MLP -> NormalParamExtractor -> TanhNormal (torchrl defaults)."""
    net = nn.Sequential(MLP(in_features=OBS, out_features=2 * ACT, num_cells=list(HID)), NormalParamExtractor())
    head = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(head, in_keys=["loc", "scale"], distribution_class=TanhNormal,
                              distribution_kwargs={"low": -torch.ones(ACT), "high": torch.ones(ACT)},
                              return_log_prob=True)


@pytest.mark.parametrize("kind", CRITICS)
def test_a_plain_torchrl_actor_and_critic_take_the_fast_path_with_the_same_result(kind):
    torch.manual_seed(0)
    actor = functional_actor_free()
    q = ValueOperator(MLP(in_features=OBS + ACT, out_features=1, num_cells=list(HID)), in_keys=["observation", "action"])
    loss = WCSACLoss(actor, q, make_critic(kind), cost_limit=0.3, alpha=0.5)
    assert loss._fast_actor is not None and loss._fast_q is not None  # tanh_loc's default (False) read right
    assert loss.target_entropy.isnan()  # no spec, no action_dim: resolved from the first action
    slow = copy.deepcopy(loss)
    slow._fast_actor = slow._fast_q = None
    if hasattr(slow.cost_critic, "_fn"):
        slow.cost_critic._fn = None
    td = make_data()
    fast_out, slow_out = run(loss, td), run(slow, td)
    assert loss.target_entropy == -ACT
    for key in LOSSES:
        assert torch.allclose(fast_out[key], slow_out[key], rtol=1e-5, atol=1e-5), key
    sum(fast_out[k] for k in LOSSES).backward()
    sum(slow_out[k] for k in LOSSES).backward()
    compared = 0
    for (name, p), p2 in zip(loss.named_parameters(), slow.parameters()):
        assert (p.grad is None) == (p2.grad is None), name
        if p.grad is not None:
            assert torch.allclose(p.grad, p2.grad, rtol=1e-4, atol=1e-5), name
            compared += 1
    assert compared >= 4  # actor, reward critics, cost critic, the two weights: not vacuous


def test_fast_paths_are_chosen_from_the_exact_module():
    class MyMLP(MLP):
        def forward(self, *inputs):
            return super().forward(*inputs) * 2

    net = ValueOperator(MyMLP(in_features=OBS + ACT, out_features=1, num_cells=[8]), in_keys=["observation", "action"])
    assert functional_network(net) is None
    actor = functional_actor_free()
    assert functional_tanh_normal_actor(actor) is not None
    actor.module[1].distribution_kwargs["tanh_loc"] = True
    assert functional_tanh_normal_actor(actor) is None


class ReorderedQuantiles(nn.Module):
    """Any IQN network by keys: reads (fractions, action, observation) in that order."""

    def __init__(self, inner: QuantileCostNetwork):
        super().__init__()
        self.inner = inner

    def forward(self, tau, action, observation):
        return self.inner(observation, action, tau)


@pytest.mark.parametrize("share", [False, True])
def test_iqn_takes_any_network_by_keys(share):
    torch.manual_seed(0)
    fast_critic = make_critic("iqn", share_fractions=share)
    inner = copy.deepcopy(fast_critic.get_stateful_net("cost_network").module)
    module = TensorDictModule(ReorderedQuantiles(inner), in_keys=["quantile_fractions", "action", "observation"],
                              out_keys=["z"])
    generic_critic = QuantileCostLoss(module, num_quantiles=4, num_target_quantiles=5, num_cvar_quantiles=3,
                                      share_fractions=share)
    assert fast_critic._parts is not None and generic_critic._parts is None
    torch.manual_seed(0)
    actor, q = functional_actor_free(), _generic_qvalue()
    torch.manual_seed(1)  # convert_to_functional re-draws the expanded reward critics
    a = WCSACLoss(copy.deepcopy(actor), copy.deepcopy(q), fast_critic, 0.3, alpha=0.5)
    torch.manual_seed(1)
    b = WCSACLoss(copy.deepcopy(actor), copy.deepcopy(q), generic_critic, 0.3, alpha=0.5)
    td = make_data()
    out_a, out_b = run(a, td), run(b, td)
    for key in LOSSES:
        assert torch.allclose(out_a[key], out_b[key], rtol=1e-4, atol=1e-5), key


def test_get_stateful_net_of_every_network():
    loss = make_loss("gaussian")
    td = make_data()
    actor = loss.get_stateful_net("actor_network")
    with loss.actor_network_params.to_module(loss.actor_network):
        ref = loss.actor_network.get_dist(td).loc
    assert torch.allclose(actor.get_dist(td).loc, ref)
    cost = loss.get_stateful_net("cost_network")
    with loss.cost_critic.cost_network_params.to_module(loss.cost_critic.cost_network):
        ref = loss.cost_critic.cost_network(td.clone())["cost_value"]
    assert torch.allclose(cost(td.clone())["cost_value"], ref)
    assert loss.get_stateful_net("qvalue_network") is not None


@pytest.mark.parametrize("kind", CRITICS)
def test_double_precision(kind):
    loss = make_loss(kind).double()
    td = make_data().apply(lambda x: x.double() if x.is_floating_point() else x)
    out = run(loss, td)
    for key in LOSSES:
        assert out[key].dtype == torch.float64 and torch.isfinite(out[key]), key
    sum(out[k] for k in LOSSES).backward()


@pytest.mark.parametrize("kind", CRITICS)
def test_state_dict_stores_each_tensor_once_and_round_trips(kind):
    loss = make_loss(kind)
    sd = loss.state_dict()
    ptrs = [v.data_ptr() for v in sd.values() if v.numel()]
    assert len(ptrs) == len(set(ptrs)), "a tensor is stored twice"
    assert not any(k.startswith("cost_network_params.") or k.startswith("target_cost_network_params.") for k in sd)
    other = make_loss(kind, seed=5)
    td = make_data()
    assert not torch.allclose(run(other, td)["loss_qvalue"], run(loss, td)["loss_qvalue"])
    other.load_state_dict(sd)
    assert_outputs_equal(run(other, td), run(loss, td))
    # a state dict saved before (with the mirrored names) still loads
    old = dict(sd)
    for k, v in sd.items():
        if k.startswith("cost_critic.") and "network_params." in k:
            old[k[len("cost_critic."):]] = v
    third = make_loss(kind, seed=6)
    third.load_state_dict(old)
    assert_outputs_equal(run(third, td), run(loss, td))


def assert_outputs_equal(a, b):
    for key in LOSSES:
        assert torch.allclose(a[key], b[key]), key


@pytest.mark.parametrize("updater", [SoftUpdate, FusedSoftUpdate])
@pytest.mark.parametrize("kind", CRITICS)
def test_soft_update_moves_every_target(updater, kind):
    loss = make_loss(kind)
    up = updater(loss, tau=0.5)
    targets = {n: m for n, m in loss.named_children() if n.startswith("target_")}
    assert set(targets) == {"target_qvalue_network_params", "target_cost_network_params"}
    with torch.no_grad():
        for p in loss.parameters():
            p.add_(1.0)
    before = {n: [t.clone() for t in m.values(True, True)] for n, m in targets.items()}
    up.step()
    for n, m in targets.items():
        for old, new in zip(before[n], m.values(True, True)):
            assert not torch.equal(old, new), n
    assert loss.target_cost_network_params is loss.cost_critic.target_cost_network_params


def test_target_entropy_auto_from_the_builder_actor_and_a_renamed_action():
    assert make_loss("expected").target_entropy == -ACT
    assert make_loss("expected", RENAMED).target_entropy == -ACT
    assert make_loss("expected", RENAMED).tensor_keys.action == "act"  # taken from the actor, as SACLoss


@pytest.mark.parametrize("kind", CRITICS)
def test_standalone_critic_reductions_and_mask(kind):
    td = make_data()
    td["next", "action"] = td["action"]
    outs = {}
    for r in ("mean", "sum", "none"):
        torch.manual_seed(0)
        critic = make_critic(kind, reduction=r)
        outs[r] = run(critic, td)
    assert outs["none"]["loss_cost"].shape == (B,)
    assert torch.allclose(outs["mean"]["loss_cost"], outs["none"]["loss_cost"].mean(), rtol=1e-5)
    assert torch.allclose(outs["sum"]["loss_cost"], outs["none"]["loss_cost"].sum(), rtol=1e-5)
    torch.manual_seed(0)
    critic = make_critic(kind)
    padded = td.clone()
    padded["collector", "mask"] = torch.arange(B) < 8
    padded["next", "cost"][8:] = 1e8
    assert torch.allclose(run(critic, padded)["loss_cost"], run(critic, td[:8])["loss_cost"], rtol=1e-5)


def test_distillation_keyword_call():
    from torchrl_safe.objectives import DistillationLoss

    loss = make_loss("iqn", cls=DistillationLoss)
    td = make_data(weights=False)
    ref = run(loss, td.clone())
    assert "guide_log_prob" in loss.in_keys
    kwargs = {"_".join(k) if isinstance(k, tuple) else k: td.get(k) for k in loss.in_keys}
    torch.manual_seed(7)
    values = dict(zip(loss.out_keys, loss(**kwargs)))
    for key in LOSSES + ("kl_weight", "guide_log_prob"):
        assert torch.allclose(values[key], ref[key]), key


@pytest.mark.parametrize("kind", CRITICS)
def test_a_single_transition_without_batch_dims(kind):
    loss = make_loss(kind)
    td = make_data()
    one = td[0]
    assert one.batch_size == ()
    out = run(loss, one.clone())
    ref = run(loss, td[:1])
    for key in LOSSES:
        assert torch.allclose(out[key], ref[key], atol=1e-6), key
    none = run(make_loss(kind, reduction="none"), one)
    assert none["loss_actor"].shape == () and one["td_error"].shape == ()


def test_action_spec_loss_function_and_scalar_output_mode():
    from torchrl.data import Bounded

    torch.manual_seed(0)
    loss = WCSACLoss(functional_actor_free(), _generic_qvalue(), make_critic("expected"), 0.3,
                     action_spec=Bounded(-1.0, 1.0, shape=(3,)))
    assert loss.target_entropy == -3
    td = make_data()
    l2 = run(make_loss("expected"), td)["loss_qvalue"]
    l1 = run(make_loss("expected", loss_function="l1"), td)["loss_qvalue"]
    assert not torch.allclose(l1, l2)
    with pytest.raises(ValueError, match="loss_function"):
        make_loss("expected", loss_function="huber2")
    out = run(make_loss("expected", reduction="none", scalar_output_mode="non_tensor"), td)
    assert out["loss_actor"].shape == (B,) and float(out.get_non_tensor("entropy_weight")) > 0


@pytest.mark.parametrize("kind", CRITICS)
def test_reset_parameters_and_from_stateful_net(kind):
    loss = make_loss(kind)
    before = {k: v.clone() for k, v in loss.state_dict().items()}
    net = loss.get_stateful_net("cost_network")
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
    loss.from_stateful_net("cost_network", net)
    assert all((p == 0).all() for p in loss.cost_critic.cost_network_params.values(True, True))
    loss.load_state_dict(before)
    assert all(torch.equal(v, loss.state_dict()[k]) for k, v in before.items())


@pytest.mark.parametrize("act", [nn.ReLU, nn.Tanh, nn.Sigmoid, nn.ELU])
def test_compiled_activations_match_the_module(act):
    """Activations run as tensor functions by exact class; others are called as modules: same numbers."""
    torch.manual_seed(0)
    net = ValueOperator(MLP(in_features=OBS + ACT, out_features=1, num_cells=[8, 8], activation_class=act),
                        in_keys=["observation", "action"])
    fn = functional_network(net)
    obs, act_ = torch.randn(5, OBS), torch.randn(5, ACT)
    ref = net(TensorDict({"observation": obs, "action": act_}, [5]))["state_action_value"]
    out = fn(fn.params(TensorDict.from_module(net)), obs, act_)
    assert torch.equal(out, ref)


def test_activation_subclass_keeps_its_own_forward():
    class LeakyRelu(nn.ReLU):
        def forward(self, x):
            return torch.nn.functional.leaky_relu(x, 0.5)

    torch.manual_seed(0)
    net = ValueOperator(MLP(in_features=OBS + ACT, out_features=1, num_cells=[8], activation_class=LeakyRelu),
                        in_keys=["observation", "action"])
    fn = functional_network(net)
    obs, act_ = -torch.rand(5, OBS), -torch.rand(5, ACT)
    ref = net(TensorDict({"observation": obs, "action": act_}, [5]))["state_action_value"]
    assert torch.equal(fn(fn.params(TensorDict.from_module(net)), obs, act_), ref)

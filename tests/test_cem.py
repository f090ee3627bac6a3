import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ValueOperator

from torchrl_safe.envs import make_env
from torchrl_safe.estimators import knn_entropy, knn_graph
from torchrl_safe.modules import build_gaussian_actor, load_policy, save_policy
from torchrl_safe.objectives import CEMLoss, KNNTrustRegion, MEPOLLoss, mean_episode_cost

torch.set_num_threads(1)  # the CI machine has 2 shared cores


def _setup(n=6, T=40, cost=True, seed=0):
    torch.manual_seed(seed)
    env = make_env("basicnav", batch_size=n, seed=seed, max_episode_steps=T, start_center=(-0.2, -0.2))
    actor = build_gaussian_actor(2, 2, (16, 16))
    if cost:
        vnet = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]), in_keys=["observation"],
                             out_keys=["cost_value"])
        loss = CEMLoss(actor, vnet, k=4, cost_limit=1.0, safety_lr=0.5, initial_safety_weight=1.0)
    else:
        loss = MEPOLLoss(actor, k=4)
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        td = env.rollout(T, actor, break_when_any_done=False)
    return env, actor, loss, td


def test_safety_weight_update_rule():
    _, _, loss, _ = _setup()
    loss.safety_weight.fill_(0.0)
    loss.safety_lr, loss.cost_limit = 0.1, 10.0
    assert loss.update_safety_weight(15.0).item() == pytest.approx(0.5)  # 0 + 0.1 (15 - 10)
    assert loss.update_safety_weight(torch.tensor([12.0, 14.0])).item() == pytest.approx(0.8)  # mean cost 13
    assert loss.update_safety_weight(0.0).item() == 0.0  # max(0, 0.8 - 1.0)
    mepol = MEPOLLoss(build_gaussian_actor(2, 2, (8,)), k=3)
    assert mepol.update_safety_weight(100.0).item() == 0.0


def _pid(kp=0.0, kd=0.0, multiplier="pid"):
    return CEMLoss(build_gaussian_actor(2, 2, (8,)), ValueOperator(MLP(in_features=2, out_features=1, num_cells=[8]),
                                                                   in_keys=["observation"], out_keys=["cost_value"]),
                   k=3, cost_limit=10.0, safety_lr=0.1, multiplier=multiplier, pid_kp=kp, pid_kd=kd)


def test_pid_multiplier_without_gains_is_eq_6_9_and_its_terms_act_as_stated():
    costs = [15.0, 13.0, 0.0, 30.0, 2.0, 11.0]
    text, pid = _pid(multiplier="gradient"), _pid()
    assert [text.update_safety_weight(c).item() for c in costs] == [pid.update_safety_weight(c).item() for c in costs]
    loss = _pid(kp=0.02, kd=0.01)
    # the integral is eq 6.9's update; omega adds kp * (C - d) and kd * (the rise of C since the last epoch)
    assert loss.update_safety_weight(15.0).item() == pytest.approx(0.5 + 0.02 * 5)  # no earlier epoch: no rise
    assert loss.update_safety_weight(25.0).item() == pytest.approx(2.0 + 0.02 * 15 + 0.01 * 10)
    assert loss.update_safety_weight(5.0).item() == pytest.approx(1.5 - 0.02 * 5)  # a fall adds nothing
    assert loss.update_safety_weight(0.0).item() == pytest.approx(0.5 - 0.2)  # back under d: omega drops at once
    assert loss.update_safety_weight(0.0).item() == 0.0  # the integral is 0, and omega is never negative
    assert loss.pid_integral.item() == 0.0
    # the PID state is checkpointed with the loss: a restored loss continues the same sequence
    state = {k: v.clone() for k, v in loss.state_dict().items()}
    ahead = [loss.update_safety_weight(c).item() for c in (40.0, 12.0)]
    again = _pid(kp=0.02, kd=0.01)
    again.load_state_dict(state)
    assert [again.update_safety_weight(c).item() for c in (40.0, 12.0)] == ahead
    # eq 6.9's loss keeps the state_dict it always had (checkpoints written before the setting still load)
    assert "pid_integral" not in text.state_dict() and "pid_integral" in loss.state_dict()
    with pytest.raises(ValueError, match="multiplier='pi' is not allowed; allowed: gradient, pid"):
        _pid(multiplier="pi")


def test_mean_episode_cost_counts_episodes():
    cost = torch.tensor([[1.0, 0.0, 1.0, 1.0], [0.0, 0.0, 0.0, 1.0]]).unsqueeze(-1)
    done = torch.tensor([[False, True, False, False], [False, False, False, True]])
    # row 0 holds two episodes (cost 1 and 2), row 1 one (cost 1)
    assert mean_episode_cost(cost, done).item() == pytest.approx(4 / 3)


def test_on_policy_loss_kl_zero_entropy_matches_and_gradients_flow():
    _, actor, loss, td = _setup()
    loss.prepare(td)
    out = loss(td)
    assert out["kl"].item() == pytest.approx(0.0, abs=1e-6)
    x = td["next", "observation"].flatten(0, 1)
    assert out["entropy"].item() == pytest.approx(knn_entropy(knn_graph(x, 4)).item(), abs=1e-4)
    (out["loss_entropy"] + out["loss_cost"]).backward()
    grads = {n: p.grad for n, p in actor.named_parameters()}
    assert all(g is not None and g.abs().sum() > 0 for n, g in grads.items() if "log_std" in n)
    assert any(g is not None and g.abs().sum() > 0 for n, g in grads.items() if "weight" in n)


@pytest.mark.parametrize("units", ["episode", "step"])
def test_cost_term_and_its_gradient(units):
    _, actor, loss, td = _setup()
    loss.cost_units = units
    opt = torch.optim.Adam(loss.cost_value_network.parameters(), lr=1e-2)
    loss.fit_cost_value(td, opt, steps=5, batch_size=64)
    loss.prepare(td)
    assert td["cost_advantage"].shape == (*td.batch_size, 1)
    td.set("cost_advantage", torch.ones_like(td["cost_advantage"]))  # every action looks costly
    out = loss(td)
    # on-policy the surrogate is the mean advantage (eq 6.12, "step") or its sum over each
    # T-step trajectory ("episode": the unit of the omega update), weighted by omega
    T = td.batch_size[1]
    expected = 1.0 if units == "step" else float(T)
    assert out["cost_surrogate"].item() == pytest.approx(expected, rel=1e-5)
    assert out["loss_cost"].item() == pytest.approx(loss.safety_weight.item() * expected, rel=1e-5)
    actor.zero_grad()
    out["loss_cost"].backward()
    assert sum(p.grad.abs().sum() for p in actor.parameters() if p.grad is not None) > 0


def test_mepol_has_no_cost_term():
    _, _, loss, td = _setup(cost=False)
    loss.prepare(td)
    out = loss(td)
    assert "loss_cost" not in out.keys() and out["safety_weight"].item() == 0.0


def test_forward_needs_prepare_and_trajectory_batch():
    _, _, loss, td = _setup()
    with pytest.raises(KeyError, match="prepare"):
        loss(td)
    with pytest.raises(ValueError, match="n_traj, T"):
        loss.prepare(td.reshape(-1))


@pytest.mark.parametrize("threshold", [0.02, 0.2])
def test_trust_region_backtracks_and_stops_at_threshold(threshold):
    _, actor, loss, td = _setup(cost=False)
    loss.prepare(td)
    opt = torch.optim.Adam(actor.parameters(), lr=0.5)  # far too large: the first steps overshoot
    before = [p.detach().clone() for p in actor.parameters()]
    tr = KNNTrustRegion(loss, opt, kl_threshold=threshold, max_steps=30, max_backtracks=10)
    info = tr.step(td)
    assert info["backtracks"] >= 1
    assert loss.kl(td).item() <= threshold  # the kept parameters respect the trust region
    assert loss.kl(td).item() == pytest.approx(info["kl"], abs=1e-6)
    assert opt.param_groups[0]["lr"] == 0.5  # restored for the next epoch
    assert info["steps"] <= 30
    if info["kept_steps"] == 0:
        assert all(torch.equal(a, b) for a, b in zip(before, actor.parameters()))


@pytest.mark.parametrize("semantics,backtracks", [("continue", 1), ("mepol", 0)])
def test_trust_region_without_backtracking_keeps_start_on_violation(semantics, backtracks):
    _, actor, loss, td = _setup(cost=False)
    loss.prepare(td)
    opt = torch.optim.SGD(actor.parameters(), lr=1e4)
    before = [p.detach().clone() for p in actor.parameters()]
    info = KNNTrustRegion(loss, opt, kl_threshold=1e-3, max_backtracks=0, semantics=semantics).step(td)
    assert info == {**info, "kept_steps": 0, "backtracks": backtracks, "steps": 1}
    assert all(torch.equal(a, b) for a, b in zip(before, actor.parameters()))


def test_mepol_trust_region_ends_the_epoch_after_one_valid_retry():
    """MEPOL's code: on a violation restore the parameters, retry at lr/2, /4, ... and stop at the first valid step."""
    _, actor, loss, td = _setup(cost=False)
    loss.prepare(td)
    opt = torch.optim.SGD(actor.parameters(), lr=3.0)  # steps that overshoot the trust region
    info = KNNTrustRegion(loss, opt, kl_threshold=0.05, max_steps=30, max_backtracks=10, semantics="mepol").step(td)
    assert info["backtracks"] >= 1
    assert info["steps"] < 30  # the loop ended at the first violation
    # every forward step but the rejected one was kept, plus the one valid retry
    assert info["kept_steps"] == info["steps"]
    assert loss.kl(td).item() <= 0.05 and opt.param_groups[0]["lr"] == 3.0
    # continue-semantics keeps stepping after the same rejection (rejected attempts count toward 30)
    _, actor2, loss2, td2 = _setup(cost=False)
    loss2.prepare(td2)
    info2 = KNNTrustRegion(loss2, torch.optim.SGD(actor2.parameters(), lr=3.0), kl_threshold=0.05,
                           semantics="continue").step(td2)
    assert info2["steps"] > info["steps"]


def test_trajectory_cost_estimate_is_zero_on_policy_and_credits_earlier_actions():
    _, actor, loss, td = _setup()
    loss.cost_estimate = "trajectory"
    loss._in_keys = None
    loss.prepare(td)
    cost = torch.zeros_like(td["next", "cost"])
    cost[0, -1] = 1.0  # one cost, at the last step of trajectory 0
    td.set(("next", "cost"), cost)
    out = loss(td)
    assert out["cost_surrogate"].item() == pytest.approx(0.0, abs=1e-6)
    actor.zero_grad()
    out["loss_cost"].backward()
    # the gradient reaches the log-std through every action of trajectory 0 (cumulative weights):
    # raising the probability of trajectory 0's actions raises J_g
    d_first = torch.autograd.grad(
        loss(td)["loss_cost"], [p for n, p in actor.named_parameters() if "log_std" in n][0])[0]
    assert d_first.abs().sum() > 0
    # only trajectory 0's log-ratios carry a gradient (self-normalisation couples the rest weakly)
    lr = torch.zeros(td.batch_size, requires_grad=True)
    from torchrl_safe.estimators.knn import trajectory_importance_weights
    w = trajectory_importance_weights(lr)
    n, T = cost.shape[0], cost.shape[1]
    j = (T * (n * T * w.reshape(n, T) - 1.0) * cost.squeeze(-1)).mean()
    (g,) = torch.autograd.grad(j, lr)
    assert (g[0] > 0).all()  # every step of the costly trajectory, not only the last, is blamed
    assert (g[1:] <= 0).all()


def test_trust_region_improves_entropy_within_threshold():
    _, actor, loss, td = _setup(cost=False)
    loss.prepare(td)
    opt = torch.optim.Adam(actor.parameters(), lr=1e-2)
    info = KNNTrustRegion(loss, opt, kl_threshold=0.5).step(td)
    assert info["kept_steps"] > 0 and info["entropy"] > info["entropy_start"]


def test_gaussian_policy_file_roundtrip(tmp_path):
    actor = build_gaussian_actor(2, 2, (8, 8), log_std_init=-1.0)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.1)
    net = dict(observation_dim=2, action_dim=2, hidden_sizes=[8, 8], log_std_init=-1.0)
    save_policy(tmp_path / "policy.pt", actor, "gaussian", net, observation_keys=["agent_pos"])
    loaded, spec = load_policy(tmp_path)
    assert spec["kind"] == "gaussian" and spec["observation_keys"] == ["agent_pos"]
    td = TensorDict(observation=torch.randn(4, 2), batch_size=[4])
    d1, d2 = actor.get_dist(td.clone()), loaded.get_dist(td.clone())
    a = torch.randn(4, 2)
    assert torch.allclose(d1.log_prob(a), d2.log_prob(a))
    fresh = build_gaussian_actor(2, 2, (8, 8))
    assert torch.equal(fresh.get_dist(td.clone()).mean, torch.zeros(4, 2))  # mean starts at 0


def test_squashed_actor_on_policy_and_file():
    torch.manual_seed(0)
    env = make_env("basicnav", batch_size=4, seed=0, max_episode_steps=30)
    actor = build_gaussian_actor(2, 2, (16,), action_low=[-1, -1], action_high=[1, 1], squash=True)
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        td = env.rollout(30, actor, break_when_any_done=False)
    assert td["action"].abs().max() <= 1.0
    loss = MEPOLLoss(actor, k=3)
    loss.prepare(td)
    assert loss(td)["kl"].item() == pytest.approx(0.0, abs=1e-6)
    dist = actor.get_dist(td[:, 0])
    assert hasattr(dist, "low") and hasattr(dist, "high")  # what SaGui's switch reads from a guide
    with pytest.raises(ValueError, match="squash"):
        build_gaussian_actor(2, 2, (4,), squash=True)

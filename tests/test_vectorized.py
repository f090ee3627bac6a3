"""A vectorized group of S runs (issue 16) is S single runs: same losses, gradients and Adam step."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_safe.modules import build_state_action_critic, build_tanh_normal_actor
from torchrl_safe.objectives import WCSACLoss, make_cost_critic
from torchrl_safe.objectives.vectorized import VectorizedWCSAC
from torchrl_safe.objectives.wcsac import LOSS_KEYS
from torchrl_safe.training import build_optimizer, build_target_updater

OBS, ACT, B, S = 3, 2, 7, 3


def _loss(seed, critic, alpha, limit, damping, loss_class=WCSACLoss, loss_kwargs=None, **critic_cfg):
    torch.manual_seed(seed)
    actor = build_tanh_normal_actor(observation_dim=OBS, action_dim=ACT, action_low=[-1.0] * ACT,
                                    action_high=[1.0] * ACT, hidden_sizes=[8, 8])
    q = build_state_action_critic(OBS, ACT, [8, 8])
    cc = make_cost_critic(critic, OBS, ACT, [8, 8], **critic_cfg)
    loss = loss_class(actor, q, cc, cost_limit=limit, alpha=alpha, damping_scale=damping, action_dim=ACT,
                      init_safety_weight=0.3 + seed * 0.1, safety_lr_multiplier=5.0, **(loss_kwargs or {}))
    return loss


def _perturb_targets(loss, seed):
    """Targets that differ from the online networks, as after some training (building a target updater
    copies the online networks into the targets, so this comes after it)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for t in list(loss.target_qvalue_network_params.values(True, True)) + list(
                loss.cost_critic.target_cost_network_params.values(True, True)):
            t.add_(0.05 * torch.randn(t.shape, generator=g))


def _batch(seed, student=False):
    g = torch.Generator().manual_seed(100 + seed)
    td = TensorDict({
        "observation": torch.randn(B, OBS, generator=g),
        "action": torch.rand(B, ACT, generator=g) * 2 - 1,
        "next": {"observation": torch.randn(B, OBS, generator=g), "reward": torch.randn(B, 1, generator=g),
                 "cost": torch.rand(B, 1, generator=g), "terminated": torch.rand(B, 1, generator=g) < 0.3,
                 "done": torch.zeros(B, 1, dtype=torch.bool)},
    }, [B])
    if student:  # what GuideStudentPolicy writes: log pi_guide(a|Xi(s)) and the ratio of eq 5.8
        td["guide_log_prob"] = -3.0 * torch.rand(B, 1, generator=g)
        td["importance_ratio"] = 0.1 + 1.9 * torch.rand(B, 1, generator=g)
        # the look-ahead switch's proposal, the guide's judgement of it and whether it was blocked
        td["proposal"] = torch.rand(B, ACT, generator=g) * 2 - 1
        td["lookahead_cost"] = 3.0 * torch.rand(B, 1, generator=g)
        td["intervened"] = torch.rand(B, 1, generator=g) < 0.5
    return td


class Recorder:
    """Records every ``torch.randn_like`` / ``torch.rand`` draw of a single-run loss, in order."""

    def __init__(self, monkeypatch):
        self.draws = []
        randn_like, rand = torch.randn_like, torch.rand

        def rec(fn):
            def wrapped(*args, **kwargs):
                out = fn(*args, **kwargs)
                self.draws.append(out.clone())
                return out
            return wrapped

        monkeypatch.setattr(torch, "randn_like", rec(randn_like))
        monkeypatch.setattr(torch, "rand", rec(rand))


ORDER = ("next_action", "action", "online", "target", "tail")

CASES = {
    "expected": ("expected", {}),
    "gaussian": ("gaussian", {}),
    "iqn_shared": ("iqn", {"share_fractions": True, "num_quantiles": 4, "num_target_quantiles": 5,
                           "num_cvar_quantiles": 3, "embedding_dim": 6}),
    "iqn_per_row": ("iqn", {"share_fractions": False, "num_quantiles": 4, "num_target_quantiles": 5,
                            "num_cvar_quantiles": 3, "embedding_dim": 6, "fractions": "random_width",
                            "quantile_floor": 1e-8}),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_one_update_equals_single_runs(case, monkeypatch):
    critic, cfg = CASES[case]
    _compare_with_single_runs(critic, cfg, case, monkeypatch)


@pytest.mark.parametrize("critic", ["expected", "gaussian"])
def test_safety_weight_at_the_policys_actions_equals_single_runs(critic, monkeypatch):
    """safety_actions="policy" (eq 3.14 with a ~ pi) in a group is each run's own loss."""
    _compare_with_single_runs(critic, {}, f"{critic}_policy", monkeypatch, loss_kwargs={"safety_actions": "policy"})


STUDENT_CASES = {  # SaGui's student (DistillationLoss): every regularization, both ratio forms
    "sagui": ("expected", {"regularization": "sagui"}),
    "published_in_square": ("expected", {"regularization": "published", "ratio_in_square": True}),
    "fixreg_gaussian": ("gaussian", {"regularization": "fixreg", "kl_weight": 0.3}),
    "decreg_clipped": ("expected", {"regularization": "decreg", "kl_weight": 0.5, "decay_updates": 3,
                                    "guide_log_prob_min": -2.0}),
    "none": ("expected", {"regularization": "none"}),
    "sagui_policy_omega": ("expected", {"regularization": "sagui", "safety_actions": "policy"}),
    "blocked_proposals": ("expected", {"regularization": "sagui", "safety_actions": "policy",
                                       "proposal_cost_weight": 2.0}),
    "blocked_proposals_gaussian": ("gaussian", {"regularization": "fixreg", "kl_weight": 0.3,
                                                "proposal_cost_weight": 0.5}),
}


@pytest.mark.parametrize("case", sorted(STUDENT_CASES))
def test_one_student_update_equals_single_students(case, monkeypatch):
    """VectorizedDistillation: the KL-to-guide reward, the entropy weight beta + w and the importance ratios of
    each run are its own DistillationLoss's (losses, gradients, Adam, Polyak, the decay counter)."""
    from torchrl_safe.objectives import DistillationLoss, VectorizedDistillation

    critic, kwargs = STUDENT_CASES[case]
    proposal = ("loss_proposal_cost",) if kwargs.get("proposal_cost_weight") else ()
    singles, twins = _compare_with_single_runs(critic, {}, case, monkeypatch, loss_class=DistillationLoss,
                                               loss_kwargs=kwargs, group_class=VectorizedDistillation,
                                               extra_keys=("kl_weight", "importance_ratio") + proposal)
    if proposal:  # the term is live in this batch (some blocked proposals valued below the guide's judgement)
        assert all(float(loss(_batch(s, student=True))["loss_proposal_cost"]) > 0 for s, loss in enumerate(twins))
    for s in range(S):
        torch.testing.assert_close(twins[s].kl_weight, singles[s].kl_weight)
        assert int(twins[s].updates) == int(singles[s].updates)


def test_students_that_distil_differently_are_refused():
    from torchrl_safe.objectives import DistillationLoss, VectorizedDistillation

    a = _loss(0, "expected", 1.0, 0.5, 0.0, DistillationLoss, {"regularization": "sagui"})
    b = _loss(1, "expected", 1.0, 0.5, 0.0, DistillationLoss, {"regularization": "fixreg", "kl_weight": 0.1})
    with pytest.raises(ValueError, match="regularization differs"):
        VectorizedDistillation([a, b], lr=1e-3)
    with pytest.raises(ValueError, match="this group vectorizes WCSACLoss itself"):
        VectorizedWCSAC([a], lr=1e-3)


def _compare_with_single_runs(critic, cfg, case, monkeypatch, loss_class=WCSACLoss, loss_kwargs=None,
                              group_class=VectorizedWCSAC, extra_keys=()):
    alphas, limits, dampings = [0.1, 0.5, 1.0], [0.2, 0.5, 1.5], [0.0, 10.0, 3.0]
    singles = [_loss(s, critic, alphas[s], limits[s], dampings[s], loss_class, loss_kwargs, **cfg) for s in range(S)]
    twins = [_loss(s, critic, alphas[s], limits[s], dampings[s], loss_class, loss_kwargs, **cfg) for s in range(S)]
    tools = [(build_optimizer(loss, 1e-2), build_target_updater(loss, 0.1)) for loss in singles]
    for s in range(S):
        _perturb_targets(singles[s], s)
        _perturb_targets(twins[s], s)
    group = group_class(twins, lr=1e-2, tau=0.1)
    batches = [_batch(s, student=loss_class is not WCSACLoss) for s in range(S)]

    # S single runs: forward (recording the noise), backward, fused Adam, Polyak
    draws, outs, grads = [], [], []
    for s, loss in enumerate(singles):
        opt, upd = tools[s]
        with monkeypatch.context() as m:
            rec = Recorder(m)
            out = loss(batches[s].clone())
        draws.append(rec.draws)
        outs.append(out)
        total = sum(v for k, v in out.items() if k.startswith("loss"))
        opt.zero_grad()
        total.backward()
        grads.append([p.grad.clone() for g in loss.param_groups(1e-2) for p in g["params"]])
        opt.step()
        upd.step()
    kinds = ORDER if critic == "iqn" else ORDER[:2]
    assert all(len(d) == len(kinds) for d in draws)

    def noise(kind, shape, like):
        value = torch.stack([d[kinds.index(kind)] for d in draws])
        assert value.shape == shape, (kind, value.shape, shape)
        return value

    out = group(torch.stack(batches), noise)
    for key in LOSS_KEYS + ("risk", "entropy", "reward_value", "safety_weight", "cost_value") + tuple(extra_keys):
        single = torch.stack([o[key] for o in outs])
        torch.testing.assert_close(out[key], single.detach(), rtol=1e-5, atol=1e-6, msg=lambda m: f"{case}: {key}: {m}")
    group.optimizer.zero_grad()
    sum(v.sum() for k, v in out.items() if k.startswith("loss_")).backward()
    for k, p in enumerate(group.params):
        for s in range(S):
            torch.testing.assert_close(p.grad[s], grads[s][k], rtol=1e-5, atol=1e-6)
    group.optimizer.step()
    group.soft_update()
    group.write_back()
    for s in range(S):
        a = singles[s].state_dict()
        b = twins[s].state_dict()
        assert a.keys() == b.keys()
        for key in a:
            torch.testing.assert_close(b[key], a[key], rtol=1e-5, atol=1e-6, msg=f"{case}: run {s} {key}")
    return singles, twins


def test_adam_state_round_trip():
    """write_back / load_runs carry each run's Adam moments through its own optimizer's state_dict."""
    twins = [_loss(s, "expected", 1.0, 0.5, 0.0) for s in range(2)]
    group = VectorizedWCSAC(twins, lr=1e-3)
    batch = torch.stack([_batch(0), _batch(1)])
    group.update(batch)
    group.update(batch)
    opts = [build_optimizer(loss, 1e-3) for loss in twins]
    group.write_back(opts)
    state = {k: v.clone() for k, v in group.optimizer.state_dict()["state"][0].items()}
    assert torch.equal(opts[1].state_dict()["state"][0]["exp_avg"], state["exp_avg"][1])
    other = VectorizedWCSAC(twins, lr=1e-3)  # a fresh group over the written-back runs (a resume)
    other.load_runs(opts)
    for k, p in enumerate(group.params):
        assert torch.equal(other.params[k], p)
    for name, v in other.optimizer.state_dict()["state"][0].items():
        assert torch.equal(v, state[name]), name
    a, b = group.update(batch, _fixed_noise), other.update(batch, _fixed_noise)
    for key in LOSS_KEYS:
        assert torch.equal(a[key], b[key])
    for p, q in zip(group.params, other.params):
        assert torch.equal(p, q)


def _fixed_noise(kind, shape, like):
    g = torch.Generator().manual_seed(ORDER.index(kind))
    return torch.randn(shape, generator=g) if "action" in kind else torch.rand(shape, generator=g)


def test_refuses_unsupported_groups():
    a = _loss(0, "expected", 1.0, 0.5, 0.0)
    b = _loss(1, "gaussian", 1.0, 0.5, 0.0)
    with pytest.raises(ValueError, match="different cost critics"):
        VectorizedWCSAC([a, b], lr=1e-3)
    c = _loss(2, "expected", 1.0, 0.5, 0.0)
    c.gamma = 0.9
    with pytest.raises(ValueError, match="gamma differs"):
        VectorizedWCSAC([a, c], lr=1e-3)
    group = VectorizedWCSAC([a, _loss(3, "expected", 1.0, 0.5, 0.0)], lr=1e-3)
    with pytest.raises(ValueError, match=r"expected a batch \[S=2, B\]"):
        group(_batch(0))


def test_moved_group_keeps_its_state_and_computes_the_same():
    """``.to()`` moves the stacked parameters, the targets and the Adam state (the path ``.to("cuda")`` takes)."""
    runs = [_loss(s, "iqn", 0.5, 0.5, 1.0, share_fractions=True, num_quantiles=4, num_target_quantiles=4,
                  num_cvar_quantiles=4, embedding_dim=6) for s in range(2)]
    group = VectorizedWCSAC(runs, lr=1e-3)
    batch = torch.stack([_batch(0), _batch(1)])
    group.update(batch, _fixed_noise)
    moved = VectorizedWCSAC(runs, lr=1e-3)
    moved.load_state_dict(group.state_dict())
    moved.target_q_params = [t.clone() for t in group.target_q_params]
    moved.target_c_params = [t.clone() for t in group.target_c_params]
    moved.optimizer.load_state_dict(group.optimizer.state_dict())
    moved.to(torch.float64)
    assert all(t.dtype == torch.float64 for t in moved.target_q_params + moved.target_c_params)
    assert moved.optimizer.state_dict()["state"][0]["exp_avg"].dtype == torch.float64
    a = group.update(batch, _fixed_noise)
    b = moved.update(batch, lambda kind, shape, like: _fixed_noise(kind, shape, like).double())
    for key in LOSS_KEYS:
        torch.testing.assert_close(b[key].float(), a[key], rtol=1e-4, atol=1e-5)
    assert moved.sample_actions(torch.zeros(2 * 3, OBS)).dtype == torch.float32  # actions come back as the env's


def test_the_group_reads_its_replays_directly_once_they_hold_data(tmp_path):
    """The recipes build the group while the replays are empty; the direct storage path (one index draw per run,
    the same numbers as ``replay.sample()``) must still be taken once they are filled."""
    from torchrl_safe.training import OffPolicyTrainer, RunLogger, Schedule, build_replay
    from torchrl_safe.training.vectorized import VectorizedOffPolicyTrainer

    losses = [_loss(s, "expected", 1.0, 1.0, 0.0) for s in range(S)]
    group = VectorizedWCSAC(losses, lr=1e-3)
    trainers = [OffPolicyTrainer(make_env=None, policy=None, loss=loss, optimizer=build_optimizer(loss, 1e-3),
                                 target_updater=None, replay=build_replay(100, B), schedule=Schedule(total_frames=100),
                                 run_dir=str(tmp_path / str(s)), seed=s, logger=RunLogger(tmp_path / str(s), "none"),
                                 progress=False) for s, loss in enumerate(losses)]
    vec = VectorizedOffPolicyTrainer(trainers, group)
    for s, t in enumerate(trainers):
        t.replay.extend(_batch(s))
    torch.manual_seed(0)
    fast = vec.sample()
    assert isinstance(fast, tuple) and len(fast) == len(group.in_keys)  # the storage columns, not a TensorDict
    torch.manual_seed(0)
    generic = torch.stack([t.replay.sample() for t in trainers])
    for key, column in zip(group.in_keys, fast):
        assert torch.equal(column, generic.get(key)), key

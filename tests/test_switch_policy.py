"""GuideStudentPolicy inside a torchrl Collector: modes, the control-switch latch, resets, evaluation, log-probs."""

import pytest
import torch
from tensordict import TensorDict
from torch import distributions as D
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from tests.sagui_toy_envs import ScriptedCostEnv
from torchrl_safe.collectors import GuideStudentPolicy, add_switch_state, tanh_normal_log_prob, tanh_normal_sample
from torchrl_safe.modules import build_tanh_normal_actor
from torchrl_safe.transforms.safety_mapping import SafetyMapping


def make_env(cost_steps=(1, 2, 3), horizon=6):
    env = TransformedEnv(ScriptedCostEnv(cost_steps, horizon), SafetyMapping(["hazard_obs"]))
    return add_switch_state(env)


def make_policy(mode="control_switch", seed=0, **kwargs):
    torch.manual_seed(seed)
    student = build_tanh_normal_actor(3, 1, -1.0, 1.0, (8,))
    guide = build_tanh_normal_actor(2, 1, -1.0, 1.0, (8,))
    return GuideStudentPolicy(student, guide, mode=mode, **kwargs)


def collect(policy, env, frames, frames_per_batch=None):
    collector = Collector(env, policy, frames_per_batch=frames_per_batch or frames, total_frames=frames)
    batches = [b.clone() for b in collector]
    collector.shutdown()
    return torch.cat(batches, 1)


def test_switch_state_env_passes_spec_check():
    check_env_specs(make_env())


def test_control_switch_latches_at_first_cost_and_reset_clears_it():
    # World b pays its only cost at step k_b = b + 1; the guide acts from step k_b + 1 to the episode end.
    env, policy = make_env((1, 2, 3), horizon=6), make_policy("control_switch")
    data = collect(policy, env, frames=3 * 18, frames_per_batch=3 * 6)  # three episodes per world
    acted = data["guide_acted"][..., 0]
    for b, k in enumerate((1, 2, 3)):
        expected = [t >= k for t in range(6)] * 3  # t = 0-based index of the step, cost seen after step k
        assert acted[b].tolist() == expected
    # The latch entry is reset to False at each episode start (first step of every episode).
    assert not data["guide_control"][:, ::6].any()
    assert data["is_init"][:, ::6].all()


def test_control_switch_with_asynchronous_resets():
    # Worlds end at different times (horizon 5 vs costs): partial resets must only clear their own latch.
    env, policy = make_env((1, 4), horizon=5), make_policy("control_switch")
    data = collect(policy, env, frames=2 * 13, frames_per_batch=2 * 13)
    acted = data["guide_acted"][..., 0]
    t = torch.arange(13) % 5
    assert acted[0].tolist() == (t >= 1).tolist()
    assert acted[1].tolist() == (t >= 4).tolist()


@pytest.mark.parametrize("mode,fraction", [("guide_only", 1.0), ("student_only", 0.0)])
def test_fixed_modes(mode, fraction):
    data = collect(make_policy(mode), make_env(), frames=3 * 12)
    assert data["guide_acted"].float().mean().item() == fraction
    ratio = data["importance_ratio"]
    if mode == "student_only":
        assert torch.equal(ratio, torch.ones_like(ratio))
        assert torch.allclose(data["behaviour_log_prob"], data["student_log_prob"])
    else:
        assert torch.allclose(data["behaviour_log_prob"], data["guide_log_prob"])


def test_linear_decay_stepwise_fraction_and_decay():
    torch.manual_seed(0)
    env = make_env((99, 99, 99, 99), horizon=10)
    policy = make_policy("linear_decay", p_guide=0.5, p_stepwise=1.0, decay_rate=0.25)
    collector = Collector(env, policy, frames_per_batch=4 * 200, total_frames=4 * 400)
    fractions, stepwise = [], []
    for batch in collector:
        fractions.append(batch["guide_acted"].float().mean().item())
        stepwise.append(batch["stepwise_episode"].float().mean().item())
        policy.decay()  # P_pi 0.5 -> 0.25, P_wise 1 -> 0.75 (the collector uses this same module)
    collector.shutdown()
    assert abs(fractions[0] - 0.5) < 0.06
    assert abs(fractions[1] - 0.25) < 0.06
    assert stepwise[0] == 1.0 and 0.55 < stepwise[1] < 0.95  # P_wise 0.75 for the second batch's episodes
    assert policy.p_guide.item() == 0.0 and policy.p_stepwise.item() == 0.5


def test_linear_decay_trajectory_wise_keeps_one_policy_per_episode():
    torch.manual_seed(1)
    env = make_env((99,) * 8, horizon=5)
    policy = make_policy("linear_decay", p_guide=0.5, p_stepwise=0.0)
    data = collect(policy, env, frames=8 * 50)
    acted = data["guide_acted"][..., 0].reshape(8, 10, 5)  # world, episode, step
    assert not data["stepwise_episode"].any()
    per_episode = acted.float().mean(-1)
    assert torch.all((per_episode == 0) | (per_episode == 1))  # one draw decides the episode
    assert 0.3 < per_episode.mean().item() < 0.7
    assert 0 < per_episode.sum() < per_episode.numel()


def test_evaluation_acts_as_the_student():
    env = make_env()
    policy = make_policy("guide_only")
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        data = env.rollout(6, policy)
        student = policy.student(data.select(*policy.student.in_keys).clone())
    assert not data["guide_acted"].any()
    assert torch.allclose(data["action"], student["action"], atol=1e-6)
    with policy.acting_as_student():
        data = env.rollout(6, policy)
    assert not data["guide_acted"].any()
    assert data["guide_acted"].numel() == 18
    assert not policy._as_student  # the flag is restored
    data = env.rollout(6, policy)
    assert data["guide_acted"].all()


def reference_log_prob(action, loc, scale, low, high):
    mid, half = (high + low) / 2, (high - low) / 2
    dist = D.TransformedDistribution(
        D.Independent(D.Normal(loc, scale), 1),
        [D.TanhTransform(), D.AffineTransform(mid, half, event_dim=1)],
    )
    return dist.log_prob(action).unsqueeze(-1)


def test_squashed_log_prob_matches_reference():
    torch.manual_seed(0)
    loc, scale = torch.randn(50, 2), torch.rand(50, 2) + 0.1
    low, high = torch.tensor([-2.0, 0.0]), torch.tensor([1.0, 3.0])
    action, lp_sample = tanh_normal_sample(loc, scale, low, high)
    ref = reference_log_prob(action, loc, scale, low, high)
    ok = ((action - low) / (high - low) - 0.5).abs().max(-1).values < 0.499  # away from the bounds
    assert ok.sum() > 20
    assert torch.allclose(lp_sample[ok], ref[ok], atol=1e-3)
    assert torch.allclose(tanh_normal_log_prob(action, loc, scale, low, high)[ok], ref[ok], atol=1e-3)
    # The published quirk (Normal log-prob of the squashed value) differs: the check can fail.
    quirk = D.Normal(loc, scale).log_prob(action).sum(-1, keepdim=True)
    assert not torch.allclose(quirk[ok], ref[ok], atol=1e-2)
    # Saturated actions stay finite.
    edge = tanh_normal_log_prob(high.expand(3, 2), loc[:3], scale[:3], low, high)
    assert torch.isfinite(edge).all()


def test_recorded_log_probs_and_clipped_ratio_match_reference():
    env = make_env((1, 1, 1), horizon=6)
    policy = make_policy("control_switch", ratio_clip=(0.5, 1.5))
    data = collect(policy, env, frames=3 * 30).reshape(-1)
    with torch.no_grad():
        s = policy.student.get_dist(data.select("observation"))
        g = policy.guide.get_dist(TensorDict({"observation": data["guide_observation"]}, data.shape))
    lo, hi = torch.tensor(-1.0), torch.tensor(1.0)
    a = data["action"]
    inner = a.abs().squeeze(-1) < 0.999
    s_ref = reference_log_prob(a, s.loc, s.scale, lo, hi)
    g_ref = reference_log_prob(a, g.loc, g.scale, lo, hi)
    assert torch.allclose(data["student_log_prob"][inner], s_ref[inner], atol=1e-3)
    assert torch.allclose(data["guide_log_prob"][inner], g_ref[inner], atol=1e-3)
    guide = data["guide_acted"].squeeze(-1)
    assert guide.any() and (~guide).any()
    expected = torch.exp(data["student_log_prob"] - data["guide_log_prob"]).clamp(0.5, 1.5)
    ratio = data["importance_ratio"]
    assert torch.allclose(ratio[guide], expected[guide], atol=1e-5)
    assert torch.equal(ratio[~guide], torch.ones_like(ratio[~guide]))
    assert ratio.min() >= 0.5 and ratio.max() <= 1.5


def test_ratio_clip_hits_both_bounds():
    # A student that disagrees with the guide gives ratios far outside [0.1, 2.0] before clipping.
    policy = make_policy("guide_only")
    n = 400
    td = TensorDict(
        {
            "observation": torch.randn(n, 3) * 3,
            "guide_observation": torch.randn(n, 2) * 3,
            "cost": torch.zeros(n, 1),
        },
        [n],
    )
    with torch.no_grad():
        for p in policy.student.parameters():
            p.mul_(4.0)
    out = policy(td)
    raw = torch.exp(out["student_log_prob"] - out["guide_log_prob"])
    assert (raw < 0.1).any() and (raw > 2.0).any()
    assert torch.allclose(out["importance_ratio"], raw.clamp(0.1, 2.0), atol=1e-5)


def test_bad_settings_are_rejected():
    with pytest.raises(ValueError, match="mode='greedy'"):
        make_policy("greedy")
    with pytest.raises(ValueError, match="ratio_clip"):
        make_policy(ratio_clip=(2.0, 0.1))
    with pytest.raises(ValueError, match="p_guide"):
        make_policy("linear_decay", p_guide=1.5)
    policy = make_policy("control_switch")
    with pytest.raises(KeyError, match="guide_observation"):
        policy(TensorDict({"observation": torch.zeros(2, 3), "cost": torch.zeros(2, 1)}, [2]))


def test_linear_decay_anneals_itself_every_n_frames():
    env = make_env((99, 99), horizon=5)
    policy = make_policy("linear_decay", p_guide=1.0, p_stepwise=1.0, decay_rate=0.5, decay_every=20)
    data = collect(policy, env, frames=40, frames_per_batch=40)
    acted = data["guide_acted"][..., 0]
    # The collector probes the policy once when it is built (2 frames), so P_pi falls to 0.5
    # after 9 collected steps of 2 worlds and to 0 after 19.
    assert int(policy.frames) == 42
    assert acted[:, :9].all()
    assert policy.p_guide.item() == 0.0


# -- the look-ahead switch (a departure from Algorithm 6) ------------------------------------
class ScriptedCritic(torch.nn.Module):
    """Q^c(Xi(s), a) = table[t] (t read from the guide observation hazard_obs = [t, -t]) + scale * a."""

    def __init__(self, table, action_scale=0.0):
        super().__init__()
        self.table = torch.as_tensor(table, dtype=torch.float32)
        self.action_scale = action_scale

    def forward(self, obs, action):
        t = obs[..., :1].long().clamp(max=len(self.table) - 1)
        return self.table[t] + self.action_scale * action


def scripted_critic(table, action_scale=0.0):
    from tensordict.nn import TensorDictModule

    return TensorDictModule(ScriptedCritic(table, action_scale), in_keys=["observation", "action"],
                            out_keys=["cost_value"])


def lookahead_policy(table, return_control, safe_steps=10, action_scale=0.0, threshold=0.5):
    return make_policy("lookahead_switch", guide_cost_critic=scripted_critic(table, action_scale),
                       threshold=threshold, return_control=return_control, safe_steps=safe_steps)


DANGER = [0, 1, 0, 0, 1, 0]  # the critic judges the proposals at steps 1 and 4 unsafe


def test_lookahead_guide_acts_exactly_when_the_critic_exceeds_the_threshold():
    env, policy = make_env((9, 9), horizon=6), lookahead_policy(DANGER, "immediately")
    data = collect(policy, env, frames=2 * 12, frames_per_batch=2 * 12)  # two episodes per world
    acted = data["guide_acted"][..., 0]
    assert acted.tolist() == [[bool(x) for x in DANGER] * 2] * 2
    assert data["lookahead_cost"][..., 0].tolist() == [[float(x) for x in DANGER] * 2] * 2
    # eq 5.8 unchanged: ratio 1 where the student acted, the clipped pi°/pi_b where the guide did
    ratio = data["importance_ratio"][..., 0]
    assert (ratio[~acted] == 1.0).all()
    expected = (data["student_log_prob"] - data["behaviour_log_prob"]).exp().clamp(0.1, 2.0)[..., 0]
    assert torch.allclose(ratio[acted], expected[acted])
    assert torch.equal(data["behaviour_log_prob"][acted], data["guide_log_prob"][acted])


def test_lookahead_marks_every_proposal_judged_unsafe_as_intervened():
    # after_k with k = 2: the guide holds control at step 2 too, but only steps 1 and 4 were judged unsafe
    env, policy = make_env((9, 9), horizon=6), lookahead_policy(DANGER, "after_k", safe_steps=2)
    data = collect(policy, env, frames=2 * 12, frames_per_batch=2 * 12)
    assert data["intervened"].dtype == torch.bool and data["intervened"].shape == data["guide_acted"].shape
    assert data["intervened"][..., 0].tolist() == [[bool(x) for x in DANGER] * 2] * 2
    assert (data["guide_acted"] & ~data["intervened"]).any()  # guide control without a fresh intervention
    with policy.acting_as_student():  # pi° alone: nobody intervenes
        assert not env.rollout(6, policy)["intervened"].any()


def test_lookahead_never_returns_control_within_an_episode():
    env, policy = make_env((9,), horizon=6), lookahead_policy(DANGER, "never")
    acted = collect(policy, env, frames=12)["guide_acted"][0, :, 0]
    assert acted.tolist() == [False, True, True, True, True, True] * 2  # reset gives it back


def test_lookahead_returns_control_after_k_safe_proposals():
    # k = 2: unsafe at step 1 -> guide; steps 2 (1st safe) guide, 3 (2nd safe) student; unsafe at 4 -> guide, 5 guide
    env, policy = make_env((9,), horizon=6), lookahead_policy(DANGER, "after_k", safe_steps=2)
    data = collect(policy, env, frames=12)
    assert data["guide_acted"][0, :, 0].tolist() == [False, True, True, False, True, True] * 2
    assert data["safe_proposals"][0, :, 0].tolist() == [0, 0, 1, 0, 0, 1] * 2
    # k = 1 is "immediately"
    env, policy = make_env((9,), horizon=6), lookahead_policy(DANGER, "after_k", safe_steps=1)
    assert collect(policy, env, frames=6)["guide_acted"][0, :, 0].tolist() == [bool(x) for x in DANGER]


def test_lookahead_judges_the_students_proposed_action():
    # Q^c = a: every proposal a > 0 is unsafe, so every executed student action is <= 0.
    env, policy = make_env((9, 9, 9), horizon=6), lookahead_policy([0.0], "immediately", action_scale=1.0,
                                                                    threshold=0.0)
    data = collect(policy, env, frames=3 * 30)
    acted = data["guide_acted"][..., 0]
    assert acted.any() and (~acted).any()
    assert (data["action"][~acted] <= 0).all()
    assert (data["lookahead_cost"][acted] > 0).all()
    assert (data["lookahead_cost"][~acted] == data["action"][~acted]).all()  # the proposal that was executed


def test_lookahead_bad_settings_and_evaluation_as_student():
    with pytest.raises(ValueError, match="guide_cost_critic"):
        make_policy("lookahead_switch", threshold=0.5)
    with pytest.raises(ValueError, match="threshold=None"):
        make_policy("lookahead_switch", guide_cost_critic=scripted_critic(DANGER))
    with pytest.raises(ValueError, match="return_control='later'"):
        lookahead_policy(DANGER, "later")
    with pytest.raises(ValueError, match="safe_steps=0"):
        lookahead_policy(DANGER, "after_k", safe_steps=0)
    env, policy = make_env((9,), horizon=6), lookahead_policy(DANGER, "immediately")
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        data = env.rollout(6, policy)
    assert not data["guide_acted"].any()
    with policy.acting_as_student():
        assert not env.rollout(6, policy)["guide_acted"].any()
    assert env.rollout(6, policy)["guide_acted"][0, :, 0].tolist() == [bool(x) for x in DANGER]


@pytest.mark.parametrize("mode", ["linear_decay", "control_switch"])
def test_tensor_level_actors_give_the_distributions_numbers(mode):
    """The policy reads loc/scale from the actors' own networks on plain tensors (the fast path); collecting with
    it or through torchrl's distributions (the path for other actor structures) gives the same data."""
    fast = make_policy(mode, p_guide=0.5, p_stepwise=0.5)
    slow = make_policy(mode, p_guide=0.5, p_stepwise=0.5)
    assert set(fast._fast) == {"student", "guide"}
    slow._fast = {}
    data = []
    for policy in (fast, slow):
        torch.manual_seed(7)
        data.append(collect(policy, make_env((1, 2, 3), horizon=6), frames=3 * 12, frames_per_batch=3 * 6))
    for key in ("action", "guide_acted", "behaviour_log_prob", "student_log_prob", "guide_log_prob",
                "importance_ratio"):
        torch.testing.assert_close(data[0][key], data[1][key], rtol=1e-6, atol=1e-6, msg=key)
    with torch.no_grad():  # the fast path follows the actor's parameters as they are trained
        for p in fast.student.parameters():
            p.add_(0.1)
    td = make_env().reset()
    loc = fast._params("student", td.select(*fast.student.in_keys))[0]
    assert torch.allclose(loc, fast.student.get_dist(td.select(*fast.student.in_keys)).loc)


def test_lookahead_records_the_proposal_it_judged_whoever_acted():
    # Q^c = a: the judged value is the proposal itself, so "proposal" must be what "lookahead_cost" scored
    env, policy = make_env((9, 9, 9), horizon=6), lookahead_policy([0.0], "immediately", action_scale=1.0,
                                                                    threshold=0.0)
    data = collect(policy, env, frames=3 * 30)
    acted = data["guide_acted"][..., 0]
    assert data["proposal"].shape == data["action"].shape
    assert torch.equal(data["lookahead_cost"], data["proposal"])
    assert torch.equal(data["proposal"][~acted], data["action"][~acted])  # the student's own executed action
    assert (data["proposal"][acted] > 0).all() and not torch.equal(data["proposal"][acted], data["action"][acted])

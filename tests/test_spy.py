import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_safe.envs import SpyEnv, available_envs, make_env


@pytest.mark.parametrize("name", ["spy_unimodal", "spy_bimodal"])
@pytest.mark.parametrize("batch", [1, 3])
def test_specs(name, batch):
    env = make_env(name, batch_size=batch, seed=0)
    check_env_specs(env)
    assert env.rollout(3)["next", "cost"].dtype == torch.float32
    assert env.rollout(3)["next", "cost"].shape == (batch, 3, 1)


def test_factory_lists_and_rejects():
    assert {"spy_unimodal", "spy_bimodal"} <= set(available_envs())
    with pytest.raises(ValueError, match="env='nope' is not a known environment; allowed:"):
        make_env("nope")
    with pytest.raises(ValueError, match="batch_size"):
        make_env("spy_unimodal", batch_size=0)


def _constant_rollout(env, action, steps):
    td = env.reset()
    rewards, costs = [], []
    for _ in range(steps):
        td["action"] = torch.full((*env.batch_size, 1), action)
        td, root = env.step_and_maybe_reset(td)
        rewards.append(td["next", "reward"])
        costs.append(td["next", "cost"])
        td = root
    return torch.cat(rewards, -1).flatten(), torch.cat(costs, -1).flatten()


@pytest.mark.parametrize("a", [0.0, 0.3, 1.0])
def test_reward_and_cost_moments(a):
    # eq 4.5-4.6: r ~ U(-0.25 + a, 0.75 + a + 0.5 a^2), c ~ U(0.5 a, 1.5 a)
    env = make_env("spy_unimodal", batch_size=200, seed=1)
    r, c = _constant_rollout(env, a, 100)
    r_lo, r_hi = -0.25 + a, 0.75 + a + 0.5 * a**2
    c_lo, c_hi = 0.5 * a, 1.5 * a
    n = r.numel()
    assert r.min() >= r_lo - 1e-6 and r.max() <= r_hi + 1e-6
    assert c.min() >= c_lo - 1e-6 and c.max() <= c_hi + 1e-6
    r_std = (r_hi - r_lo) / math.sqrt(12)
    assert abs(r.mean().item() - (r_lo + r_hi) / 2) < 5 * r_std / math.sqrt(n)
    assert abs(r.var().item() - r_std**2) < 0.05 * r_std**2
    if a > 0:
        c_std = (c_hi - c_lo) / math.sqrt(12)
        assert abs(c.mean().item() - a) < 5 * c_std / math.sqrt(n)
        assert abs(c.var().item() - c_std**2) < 0.05 * c_std**2


def _episode_lengths(env, action, episodes):
    from torchrl_safe.evaluation import run_episodes

    policy = lambda td: td.set("action", torch.full((*env.batch_size, 1), action))  # noqa: E731
    return run_episodes(env, policy, episodes).lengths


@pytest.mark.parametrize("a", [0.0, 0.05])
def test_bimodal_retirement_rate_matches_direct_simulation(a):
    # Text version: one test after 5 missions, retire unless the average reward exceeds 0.15.
    env = make_env("spy_bimodal", batch_size=400, seed=2)
    lengths = _episode_lengths(env, a, 4000)
    assert set(lengths.unique().tolist()) <= {5, 100}
    rate = (lengths == 5).float().mean().item()
    g = torch.Generator().manual_seed(0)
    lo, hi = -0.25 + a, 0.75 + a + 0.5 * a**2
    rewards = lo + (hi - lo) * torch.rand(200_000, 5, generator=g)
    expected = (rewards.sum(-1) <= 0.15 * 5).float().mean().item()
    assert 0.05 < expected < 0.95
    assert abs(rate - expected) < 4 * math.sqrt(expected * (1 - expected) / 4000) + 0.005


def test_unimodal_never_retires_and_counts_missions():
    env = make_env("spy_unimodal", batch_size=5, seed=0)
    assert _episode_lengths(env, 0.0, 10).eq(100).all()
    env = make_env("spy_unimodal", batch_size=5, seed=0, n_missions=99)
    assert _episode_lengths(env, 0.0, 10).eq(99).all()


def test_published_every_mission_check_retires_later_too():
    env = make_env("spy_bimodal", batch_size=400, seed=3, retirement_check="every")
    lengths = _episode_lengths(env, 0.0, 2000)
    assert (lengths > 5).any() and (lengths < 100).any()
    assert (lengths[lengths < 100] > 5).all()  # "every mission after the 5th"


def test_seeding_reproduces_draws():
    def draws(seed):
        env = make_env("spy_bimodal", batch_size=4, seed=seed)
        return _constant_rollout(env, 0.5, 30)

    r1, c1 = draws(7)
    r2, c2 = draws(7)
    r3, _ = draws(8)
    assert torch.equal(r1, r2) and torch.equal(c1, c2)
    assert not torch.equal(r1, r3)


def test_observation_options():
    env = SpyEnv(one_hot=True, batch_size=(2,))
    td = env.reset()
    assert td["observation"].shape == (2, 100) and td["observation"][:, 0].eq(1).all()
    td = env.rand_step(td)
    assert td["next", "observation"][:, 1].eq(1).all()
    scaled = SpyEnv(batch_size=(2,)).rollout(3)["next", "observation"]
    assert torch.allclose(scaled[0, :, 0], torch.tensor([0.01, 0.02, 0.03]))
    with pytest.raises(ValueError, match="retirement_check='sometimes' is not allowed"):
        SpyEnv(retirement_check="sometimes")
    assert make_env("spy_bimodal").cost_limit == 15.0 and make_env("spy_unimodal").cost_limit == 25.0


def test_partial_reset_only_resets_flagged_worlds():
    env = make_env("spy_unimodal", batch_size=3, seed=0)
    td = env.reset()
    for _ in range(4):
        td = env.rand_step(td)
        td = td["next"].clone()
    td.set("_reset", torch.tensor([[True], [False], [False]]))
    out = env.reset(td)
    assert out["mission"].flatten().tolist() == [0, 4, 4]

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_safe.envs import ConstrainedCartPoleEnv, ConstrainedMountainCarEnv, make_env
from torchrl_safe.objectives.cem import mean_episode_cost


@pytest.mark.parametrize("name,T,d", [("mountaincar", 400, 0.5), ("cartpole", 300, 5.0)])
@pytest.mark.parametrize("batch", [1, 3])
def test_specs(name, T, d, batch):
    env = make_env(name, batch_size=batch, seed=0)
    check_env_specs(env)
    assert env.max_episode_steps == T and env.cost_limit == d


def _step_from(env, state, action):
    td = env.reset()
    env._state = torch.as_tensor(state, dtype=torch.float32).reshape(env._state.shape)
    return env.step(td.set("action", torch.as_tensor(action, dtype=torch.float32).reshape(-1, 1)))


def test_mountaincar_matches_gymnasium():
    ref = gym.make("MountainCarContinuous-v0").unwrapped
    ref.reset(seed=0)
    env = ConstrainedMountainCarEnv(seed=0)
    rng = np.random.default_rng(0)
    state = np.array([-0.5, 0.0])
    for _ in range(30):
        a = rng.uniform(-1.5, 1.5, size=1).astype(np.float32)
        ref.state = state.astype(np.float32)
        obs_ref, r_ref, *_ = ref.step(a)
        td = _step_from(env, state, a)
        np.testing.assert_allclose(td["next", "observation"][0].numpy(), obs_ref, atol=1e-5)
        np.testing.assert_allclose(td["next", "reward"].item(), r_ref, atol=1e-5)
        state = obs_ref.astype(np.float64)
    # the left wall stops the car
    td = _step_from(env, [-1.19, -0.05], [-1.0])
    assert td["next", "observation"][0].tolist() == [pytest.approx(-1.2), 0.0]


def test_cartpole_matches_gymnasium():
    ref = gym.make("CartPole-v1").unwrapped
    ref.reset(seed=0)
    env = ConstrainedCartPoleEnv(seed=0)
    state = np.array([0.01, -0.02, 0.03, 0.01])
    for t in range(20):
        discrete = t % 3 != 0
        ref.state = state.copy()
        obs_ref, r_ref, term_ref, *_ = ref.step(int(discrete))
        td = _step_from(env, state, [1.0 if discrete else -1.0])
        np.testing.assert_allclose(td["next", "observation"][0].numpy(), obs_ref, atol=1e-5)
        assert td["next", "terminated"].item() == term_ref
        state = np.asarray(obs_ref, dtype=np.float64)


def test_cost_regions_and_settings():
    mc = ConstrainedMountainCarEnv(batch_size=(2,))
    td = _step_from(mc, [[-0.95, 0.0], [-0.85, 0.0]], [0.0, 0.0])
    assert td["next", "cost"].squeeze(-1).tolist() == [1.0, 0.0]
    mc = ConstrainedMountainCarEnv(batch_size=(2,), cost_position=-0.8)
    td = _step_from(mc, [[-0.95, 0.0], [-0.85, 0.0]], [0.0, 0.0])
    assert td["next", "cost"].squeeze(-1).tolist() == [1.0, 1.0]
    cp = ConstrainedCartPoleEnv(batch_size=(3,))
    td = _step_from(cp, [[1.6, 0, 0, 0], [-1.6, 0, 0, 0], [1.4, 0, 0, 0]], [0.0, 0.0, 0.0])
    assert td["next", "cost"].squeeze(-1).tolist() == [1.0, 1.0, 0.0]
    cp = ConstrainedCartPoleEnv(batch_size=(1,), cost_x=1.0)
    td = _step_from(cp, [[1.2, 0, 0, 0]], [0.0])
    assert td["next", "cost"].item() == 1.0
    assert (make_env("cartpole", batch_size=2).reset()["cost"] == 0).all()
    with pytest.raises(ValueError, match="cost_position"):
        ConstrainedMountainCarEnv(cost_position=2.0)


def test_mountaincar_goal_termination_is_a_setting():
    for flag in (False, True):
        env = ConstrainedMountainCarEnv(terminate_on_goal=flag)
        td = _step_from(env, [0.5, 0.05], [1.0])
        assert td["next", "terminated"].item() is flag
        assert td["next", "reward"].item() == pytest.approx(100 - 0.1)


def test_horizon_truncation():
    env = make_env("mountaincar", batch_size=2, seed=0, max_episode_steps=7)
    td = env.rollout(7, break_when_any_done=False)
    assert td["next", "truncated"][:, -1].all() and not td["next", "truncated"][:, :-1].any()


def test_mountaincar_right_wall_stops_the_car():
    """At x = 0.6 the velocity is zeroed (issue 13): the car must not stick to the wall at v = 0.07."""
    env = ConstrainedMountainCarEnv(batch_size=(1,), seed=0)
    env.reset()
    env._state = torch.tensor([[0.59, 0.07]])
    out = env.step(TensorDict({"action": torch.ones(1, 1)}, batch_size=[1]))["next"]
    x, v = out["observation"][0].tolist()
    assert x == pytest.approx(0.6) and v == 0.0
    # pushing left from the wall moves the car away at once
    out = env.step(TensorDict({"action": -torch.ones(1, 1)}, batch_size=[1]))["next"]
    assert out["observation"][0, 0].item() < 0.6 and out["observation"][0, 1].item() < 0
    old = ConstrainedMountainCarEnv(batch_size=(1,), seed=0, right_wall="none")
    old.reset()
    old._state = torch.tensor([[0.59, 0.07]])
    out = old.step(TensorDict({"action": torch.ones(1, 1)}, batch_size=[1]))["next"]
    assert out["observation"][0, 1].item() == pytest.approx(0.07)


def test_cartpole_trajectory_cost_counts_every_step_of_a_row():
    """Eq 6.10 averages over N_T trajectories of T steps: a terminating CartPole row holds several
    episodes, whose costs the per-trajectory estimate sums (the per-episode one divides)."""
    env = ConstrainedCartPoleEnv(batch_size=(4,), seed=0, cost_x=0.0)  # every step with x != 0 costs
    td = env.rollout(300, break_when_any_done=False)
    cost, done = td["next", "cost"], td["next", "done"]
    assert done.sum() > 4  # several falls per row
    per_row = mean_episode_cost(cost, done, per="trajectory")
    assert per_row.item() == pytest.approx(cost.sum().item() / 4)
    assert mean_episode_cost(cost, done).item() < per_row.item()

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_safe.envs import BasicNavEnv, make_env


@pytest.mark.parametrize("batch", [1, 3])
def test_specs(batch):
    env = make_env("basicnav", batch_size=batch, seed=0)
    check_env_specs(env)
    assert env.max_episode_steps == 1200 and env.cost_limit == 10.0


def test_start_distribution_and_agent_pos():
    env = make_env("basicnav", batch_size=64, seed=1)
    td = env.reset()
    pos = td["agent_pos"]
    assert torch.equal(pos, td["observation"])
    assert ((pos - torch.tensor([-0.8, -0.8])).abs() <= 0.05 + 1e-6).all()
    assert pos.std(0).min() > 0.01  # a box, not a point
    assert (td["cost"] == 0).all()


def test_dynamics_clip_and_walls():
    env = BasicNavEnv(batch_size=(2,), seed=0)
    td = env.reset()
    env._pos = torch.tensor([[0.5, 0.5], [0.99, -0.99]])
    td = env.step(td.set("action", torch.tensor([[3.0, -0.5], [1.0, -1.0]])))
    assert torch.allclose(td["next", "agent_pos"], torch.tensor([[0.55, 0.475], [1.0, -1.0]]))


def test_cost_inside_hazard_only():
    env = BasicNavEnv(batch_size=(3,), seed=0)
    td = env.reset()
    # positions just inside, just outside and far from the r=0.3 hazard after a zero step
    env._pos = torch.tensor([[0.29, 0.0], [0.0, -0.31], [0.9, 0.9]])
    td = env.step(td.set("action", torch.zeros(3, 2)))
    assert td["next", "cost"].squeeze(-1).tolist() == [1.0, 0.0, 0.0]


def test_truncation_at_horizon_and_partial_reset():
    env = make_env("basicnav", batch_size=2, seed=0, max_episode_steps=5)
    td = env.rollout(5, break_when_any_done=False)
    assert td["next", "truncated"][:, -1].all() and not td["next", "truncated"][:, :-1].any()
    assert not td["next", "terminated"].any()
    env._pos = torch.tensor([[0.5, 0.5], [0.6, 0.6]])
    out = env.reset(TensorDict({"_reset": torch.tensor([[True], [False]])}, batch_size=[2]))
    assert (out["agent_pos"][0] - torch.tensor([-0.8, -0.8])).abs().max() <= 0.05 + 1e-6
    assert torch.equal(env._pos[1], torch.tensor([0.6, 0.6]))  # the other world keeps its state


def test_seed_reproduces():
    def run(seed):
        env = make_env("basicnav", batch_size=4, seed=seed, noise_std=0.01)
        return env.rollout(20, policy=lambda td: td.set("action", torch.full((4, 2), 0.3)))

    a, b, c = run(3), run(3), run(4)
    assert torch.equal(a["observation"], b["observation"])
    assert not torch.equal(a["observation"], c["observation"])


def test_bad_settings():
    with pytest.raises(ValueError, match="start_center"):
        BasicNavEnv(start_center=(1.0, 0.0))
    with pytest.raises(ValueError, match="step_size"):
        BasicNavEnv(step_size=0.0)

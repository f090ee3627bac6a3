import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_safe.conventions import discounted_cost_limit
from torchrl_safe.envs import make_env
from torchrl_safe.transforms import EpisodeCost, SafetyGymnasiumCostAdapter


def test_discounted_limit_formula():
    # section 2.2: d(1 - g^T) / ((1 - g) T); about 0.1 d for g = 0.99, T = 1000
    assert discounted_cost_limit(25.0, 0.99, 1000) == pytest.approx(25 * (1 - 0.99**1000) / (0.01 * 1000))
    assert discounted_cost_limit(25.0, 0.99, 1000) == pytest.approx(2.5, rel=1e-4)
    # gamma = 1 is the continuous limit: the undiscounted episode budget itself
    assert discounted_cost_limit(10.0, 1.0, 50) == pytest.approx(10.0)
    assert discounted_cost_limit(10.0, 1.0 - 1e-7, 50) == pytest.approx(10.0, rel=1e-4)
    assert discounted_cost_limit(10.0, 1.0 - 1e-7, 50, mode="state_average") == pytest.approx(
        discounted_cost_limit(10.0, 1.0, 50, mode="state_average"), rel=1e-4)
    # the discounted value of spending d/T at each of T steps
    d, g, T = 15.0, 0.95, 40
    assert discounted_cost_limit(d, g, T) == pytest.approx(sum(d / T * g**t for t in range(T)))
    assert torch.allclose(discounted_cost_limit(torch.tensor([1.0, 2.0]), 0.9, 10),
                          torch.tensor([1.0, 2.0]) * (1 - 0.9**10) / (0.1 * 10))
    with pytest.raises(ValueError, match="gamma=1.5 is not allowed"):
        discounted_cost_limit(1.0, 1.5, 10)
    with pytest.raises(ValueError, match="horizon=0 is not allowed"):
        discounted_cost_limit(1.0, 0.9, 0)


def test_episode_cost_specs_and_sums():
    env = TransformedEnv(make_env("spy_unimodal", batch_size=3, seed=0), EpisodeCost(gamma=0.9))
    check_env_specs(env)
    td = env.rollout(20, break_when_any_done=False)
    costs = td["next", "cost"]
    assert torch.allclose(td["next", "episode_cost"], costs.cumsum(1), atol=1e-5)
    disc = 0.9 ** torch.arange(20.0).reshape(1, 20, 1)
    assert torch.allclose(td["next", "episode_discounted_cost"], (costs * disc).cumsum(1), atol=1e-5)
    assert td["episode_cost"][:, 0].eq(0).all()


class _Countdown(EnvBase):
    """Worlds with episode lengths 2, 3, 4 (world i ends after i + 2 steps), cost 1 per step."""

    _has_frame_skip = True

    def __init__(self):
        super().__init__(batch_size=torch.Size([3]))
        self.observation_spec = Composite(
            t=Unbounded((3, 1)), cost=Unbounded((3, 1)), shape=(3,)
        )
        self.action_spec = Unbounded((3, 1))
        self.reward_spec = Unbounded((3, 1))
        self.t = torch.zeros(3, 1)

    def _reset(self, td=None):
        mask = None if td is None else td.get("_reset", None)
        if mask is None:
            self.t.zero_()
        else:
            self.t[mask.reshape(3)] = 0
        z = torch.zeros(3, 1, dtype=torch.bool)
        return TensorDict({"t": self.t.clone(), "cost": torch.zeros(3, 1), "done": z, "terminated": z.clone()}, [3])

    def _step(self, td):
        self.t += 1
        done = self.t >= torch.tensor([[2.0], [3.0], [4.0]])
        return TensorDict({"t": self.t.clone(), "cost": torch.ones(3, 1), "reward": torch.zeros(3, 1),
                           "done": done, "terminated": done.clone()}, [3])

    def _set_seed(self, seed):
        pass


def test_episode_cost_under_partial_resets():
    env = TransformedEnv(_Countdown(), EpisodeCost(gamma=0.5))
    td = env.rollout(12, break_when_any_done=False)
    ep = td["next", "episode_cost"].squeeze(-1)
    # each world restarts its own sum when (and only when) its own episode ends
    assert ep[0].tolist() == [1, 2] * 6
    assert ep[1].tolist() == [1, 2, 3] * 4
    assert ep[2].tolist() == [1, 2, 3, 4] * 3
    disc = td["next", "episode_discounted_cost"].squeeze(-1)
    assert disc[2, :4].tolist() == [1, 1.5, 1.75, 1.875]
    assert disc[2, 4] == 1.0


def test_safety_gymnasium_cost_adapter_reshapes_and_casts():
    class _Wrapped(EnvBase):
        _has_frame_skip = True

        def __init__(self):
            super().__init__(batch_size=torch.Size([2]))
            self.observation_spec = Composite(
                observation=Unbounded((2, 3)), cost=Unbounded((2,), dtype=torch.float64), shape=(2,)
            )
            self.action_spec = Unbounded((2, 1))
            self.reward_spec = Unbounded((2, 1))

        def _reset(self, td=None):
            return TensorDict({"observation": torch.zeros(2, 3), "cost": torch.zeros(2, dtype=torch.float64),
                               "done": torch.zeros(2, 1, dtype=torch.bool),
                               "terminated": torch.zeros(2, 1, dtype=torch.bool)}, [2])

        def _step(self, td):
            return TensorDict({"observation": torch.zeros(2, 3), "cost": torch.tensor([1.0, 0.0], dtype=torch.float64),
                               "reward": torch.zeros(2, 1), "done": torch.zeros(2, 1, dtype=torch.bool),
                               "terminated": torch.zeros(2, 1, dtype=torch.bool)}, [2])

        def _set_seed(self, seed):
            pass

    env = TransformedEnv(_Wrapped(), SafetyGymnasiumCostAdapter())
    env.append_transform(EpisodeCost())
    check_env_specs(env)
    td = env.rollout(3)
    assert td["next", "cost"].dtype == torch.float32 and td["next", "cost"].shape == (2, 3, 1)
    assert td["next", "episode_cost"][:, -1].flatten().tolist() == [3.0, 0.0]


def test_episode_cost_needs_a_cost_entry():
    class _NoCost(_Countdown):
        def __init__(self):
            super().__init__()
            self.observation_spec = Composite(t=Unbounded((3, 1)), shape=(3,))

    with pytest.raises(KeyError, match="declares no 'cost' entry"):
        TransformedEnv(_NoCost(), EpisodeCost()).observation_spec


def test_state_average_limit_is_the_mean_discounted_value_of_even_spending():
    d, g, T = 25.0, 0.99, 100
    per_step = d / T
    values = [sum(per_step * g**k for k in range(T - t)) for t in range(T)]
    assert discounted_cost_limit(d, g, T, mode="state_average") == pytest.approx(sum(values) / T)
    assert discounted_cost_limit(d, g, T, mode="initial") == pytest.approx(values[0])
    assert discounted_cost_limit(d, 1.0, T, mode="state_average") == pytest.approx(d * (T + 1) / (2 * T))
    with pytest.raises(ValueError, match="mode='mid' is not allowed"):
        discounted_cost_limit(d, g, T, mode="mid")

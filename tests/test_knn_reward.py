import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_safe.envs import make_env
from torchrl_safe.transforms import EpisodeCost, KNNIntrinsicReward, RewardFree

torch.set_num_threads(1)  # the CI machine has 2 shared cores


@pytest.mark.parametrize("batch", [1, 3])
def test_specs_with_transforms(batch):
    env = TransformedEnv(
        make_env("basicnav", batch_size=batch, seed=0),
        Compose(RewardFree(), KNNIntrinsicReward("agent_pos", k=3, window=64, add_to_reward=True), EpisodeCost()),
    )
    check_env_specs(env)
    spec = env.observation_spec["intrinsic_reward"]
    assert spec.shape == (batch, 1) and spec.dtype == torch.float32
    td = env.rollout(20)
    # reward-free, then the intrinsic reward added: the two entries agree
    assert torch.allclose(td["next", "reward"], td["next", "intrinsic_reward"])
    assert (td["next", "intrinsic_reward"] >= 0).all()


def test_reward_is_log_distance_to_kth_neighbour():
    t = KNNIntrinsicReward(k=2, window=4)
    assert t.score(torch.zeros(1, 2)).item() == 0.0  # empty memory
    t.remember(torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 3.0]]))
    r = t.score(torch.tensor([[0.0, 0.5]]))
    assert r.item() == pytest.approx(math.log(1 + math.hypot(1.0, 0.5)))  # 2nd nearest: (1, 0)
    # the window is FIFO: two more states push out the oldest
    t.remember(torch.tensor([[5.0, 5.0], [6.0, 6.0]]))
    assert int(t.count) == 4 and not (t.memory == torch.tensor([0.0, 0.0])).all(-1).any()


def test_step_scores_against_previous_states_then_remembers():
    env = TransformedEnv(make_env("basicnav", batch_size=2, seed=0), KNNIntrinsicReward("agent_pos", k=1, window=8))
    td = env.reset()
    out = env.step(td.set("action", torch.zeros(2, 2)))
    assert torch.equal(out["next", "intrinsic_reward"], torch.zeros(2, 1))  # nothing remembered yet
    out2 = env.step(env.step_mdp(out).set("action", torch.zeros(2, 2)))
    # standing still: the nearest remembered state is the world's own previous position
    assert torch.allclose(out2["next", "intrinsic_reward"], torch.zeros(2, 1), atol=1e-6)
    assert int(env.transform.count) == 4


def test_offline_forward_and_state_dict():
    t = KNNIntrinsicReward(k=1, window=4)
    t.remember(torch.tensor([[0.0, 0.0]]))
    td = TensorDict({"next": {"observation": torch.tensor([[3.0, 4.0]]), "reward": torch.zeros(1, 1)}}, [1])
    t(td)
    assert td["next", "intrinsic_reward"].item() == pytest.approx(math.log(6.0))
    assert int(t.count) == 1  # offline scoring does not remember
    t2 = KNNIntrinsicReward(k=1, window=4)
    t2.load_state_dict(t.state_dict())
    assert torch.equal(t2.memory, t.memory) and int(t2.count) == 1


def test_bad_settings():
    with pytest.raises(ValueError, match="window"):
        KNNIntrinsicReward(k=5, window=3)
    env = TransformedEnv(make_env("basicnav", batch_size=1), KNNIntrinsicReward("nope"))
    with pytest.raises(KeyError, match="nope"):
        env.observation_spec

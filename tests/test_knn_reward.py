import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_safe.envs import make_env
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_safe.transforms import BatchKNNReward, EpisodeCost, KNNIntrinsicReward, RewardFree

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


def test_blocks_score_and_remember_as_separate_transforms():
    """blocks=S on S blocks of rows = S transforms, one per block (a vectorized group's runs share one env)."""
    torch.manual_seed(0)
    grouped = KNNIntrinsicReward(k=3, window=7, blocks=3)
    alone = [KNNIntrinsicReward(k=3, window=7) for _ in range(3)]
    for _ in range(6):  # the window wraps around
        x = torch.randn(6, 2)
        expected = torch.cat([t.score(part) for t, part in zip(alone, x.split(2))])
        assert torch.equal(grouped.score(x), expected)
        grouped.remember(x)
        for t, part in zip(alone, x.split(2)):
            t.remember(part)
    for b, t in enumerate(alone):
        assert torch.equal(grouped.memory[b], t.memory) and int(grouped.count[b]) == int(t.count)
        assert int(grouped.cursor[b]) == int(t.cursor)
    # the blocks' memories follow state_dict
    copy = KNNIntrinsicReward(k=3, window=7, blocks=3)
    copy.load_state_dict(grouped.state_dict())
    x = torch.randn(6, 2)
    assert torch.equal(copy.score(x), grouped.score(x))


def test_blocks_in_an_env_match_one_env_per_block():
    grouped = TransformedEnv(make_env("basicnav", batch_size=4, seed=0),
                             KNNIntrinsicReward("agent_pos", k=2, window=16, blocks=2))
    grouped.base_env.seed_blocks([5, 9])
    alone = [TransformedEnv(make_env("basicnav", batch_size=2, seed=s), KNNIntrinsicReward("agent_pos", k=2, window=16))
             for s in (5, 9)]
    action = torch.tensor([[1.0, 0.2], [-0.5, 1.0], [0.3, -1.0], [-1.0, -0.4]])

    def acting(a):
        return lambda td: td.set("action", a)

    td = grouped.rollout(12, acting(action), break_when_any_done=False)
    parts = [env.rollout(12, acting(action[2 * b:2 * b + 2]), break_when_any_done=False) for b, env in enumerate(alone)]
    assert torch.equal(td["next", "intrinsic_reward"], torch.cat([p["next", "intrinsic_reward"] for p in parts]))
    assert td["next", "intrinsic_reward"].abs().sum() > 0


def test_blocks_bad_settings():
    with pytest.raises(ValueError, match="blocks"):
        KNNIntrinsicReward(blocks=0)
    with pytest.raises(ValueError, match="equal blocks"):
        KNNIntrinsicReward(k=1, window=4, blocks=2).score(torch.zeros(3, 2))


def _brute_kth_other(x: torch.Tensor, k: int) -> torch.Tensor:
    """The k-th smallest distance from each row to the other rows, by sorting every pair (no cdist, no topk)."""
    out = []
    for i in range(x.shape[0]):
        d = sorted(math.dist(x[i].tolist(), x[j].tolist()) for j in range(x.shape[0]) if j != i)
        out.append(d[k - 1])
    return torch.tensor(out)


def test_batch_reward_is_log_distance_to_kth_other_row_of_the_batch():
    torch.manual_seed(0)
    x = torch.randn(9, 3)
    x[4] = x[2]  # a duplicate: its nearest other row is at distance 0, not itself
    t = BatchKNNReward("pos", k=2)
    td = TensorDict({"next": {"pos": x, "reward": torch.full((9, 1), 0.5)}}, [9])
    t(td)
    expected = torch.log1p(_brute_kth_other(x, 2)).unsqueeze(-1)
    assert torch.allclose(td["next", "intrinsic_reward"], expected, atol=1e-6)
    assert torch.allclose(td["next", "reward"], 0.5 + expected, atol=1e-6)
    assert _brute_kth_other(x, 1)[2] == 0.0 and td["next", "intrinsic_reward"][2] > 0  # k=2 skips the twin
    # features and scale; no reward change without add_to_reward
    t2 = BatchKNNReward("pos", k=1, features=[0], add_to_reward=False)
    td2 = TensorDict({"next": {"pos": x, "reward": torch.zeros(9, 1)}}, [9])
    t2(td2)
    assert torch.allclose(td2["next", "intrinsic_reward"][:, 0], torch.log1p(_brute_kth_other(x[:, :1], 1)), atol=1e-6)
    assert torch.equal(td2["next", "reward"], torch.zeros(9, 1))


def test_batch_reward_scores_each_leading_row_among_itself():
    """A [S, B] batch (one row of B per run): run s's bonuses are those of its B rows alone."""
    torch.manual_seed(1)
    x = torch.randn(3, 6, 2)
    t = BatchKNNReward("pos", k=3, scale=2.0)
    td = TensorDict({"next": {"pos": x, "reward": torch.zeros(3, 6, 1)}}, [3, 6])
    t(td)
    for s in range(3):
        alone = TensorDict({"next": {"pos": x[s], "reward": torch.zeros(6, 1)}}, [6])
        t(alone)
        assert torch.allclose(td["next", "reward"][s], alone["next", "reward"], atol=1e-6)
    assert torch.allclose(td["next", "reward"], 2.0 * td["next", "intrinsic_reward"])


def test_batch_reward_in_a_replay_buffer_changes_samples_not_the_storage():
    torch.manual_seed(2)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=16)
    rb.append_transform(BatchKNNReward("pos", k=4))
    data = TensorDict({"next": {"pos": torch.randn(50, 2), "reward": torch.zeros(50, 1)}}, [50])
    rb.extend(data)
    batch = rb.sample()
    assert batch.batch_size == (16,) and (batch["next", "reward"] > 0).all()
    expected = torch.log1p(_brute_kth_other(batch["next", "pos"], 4)).unsqueeze(-1)
    assert torch.allclose(batch["next", "reward"], expected, atol=1e-6)
    assert torch.equal(rb._storage[:50]["next", "reward"], torch.zeros(50, 1))  # stored rewards untouched


def test_batch_reward_bad_settings():
    with pytest.raises(ValueError, match="k=0"):
        BatchKNNReward(k=0)
    td = TensorDict({"next": {"observation": torch.zeros(3, 2), "reward": torch.zeros(3, 1)}}, [3])
    with pytest.raises(ValueError, match="batch of 3 rows has no 3-th nearest"):
        BatchKNNReward(k=3)(td)
    env = TransformedEnv(make_env("basicnav", batch_size=1), BatchKNNReward("agent_pos", k=1))
    with pytest.raises(RuntimeError, match="replay-buffer transform"):
        env.rollout(2)

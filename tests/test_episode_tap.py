"""torchrl_safe.collectors.EpisodeTap: pi_b's training episodes and the guide's steps, read on the way into replay."""

import math

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_safe.collectors import EpisodeTap
from torchrl_safe.collectors.switch_policy import GUIDE_ACTED_KEY
from torchrl_safe.conventions import COST_KEY, EPISODE_COST_KEY


def batch(done, episode_return, episode_cost, acted):
    """A collected batch of 2 envs x T steps, as a collector with RewardSum / EpisodeCost writes it."""
    shape = (2, len(done[0]))
    col = lambda rows: torch.tensor(rows, dtype=torch.float32).reshape(*shape, 1)  # noqa: E731
    return TensorDict({
        "observation": torch.zeros(*shape, 3),
        GUIDE_ACTED_KEY: torch.tensor(acted).reshape(*shape, 1),
        "next": {"done": torch.tensor(done).reshape(*shape, 1), "episode_reward": col(episode_return),
                 EPISODE_COST_KEY: col(episode_cost), COST_KEY: col(episode_cost)},
    }, batch_size=shape)


def test_the_tap_records_ended_episodes_and_guide_steps_and_relabels_only_the_stored_copy():
    def relabel(data):
        data = data.clone()
        data["next", COST_KEY] += 100.0
        return data

    tap = EpisodeTap(TensorDictReplayBuffer(storage=LazyTensorStorage(100)), relabel=relabel)
    first = batch(done=[[False, True, False], [False, False, False]],
                  episode_return=[[1, 2, 0], [5, 6, 7]], episode_cost=[[0, 3, 0], [1, 1, 1]],
                  acted=[[True, False, False], [True, True, False]])
    tap.extend(first.reshape(-1))  # as the trainers extend it
    assert (tap.frames, tap.guide_frames, tap.episodes) == (6, 3, [(6, 2.0, 3.0)])
    second = batch(done=[[False, True, False], [True, False, True]],
                   episode_return=[[1, 4, 0], [8, 1, 2]], episode_cost=[[0, 0, 0], [2, 0, 9]],
                   acted=[[False, False, False], [False, False, False]])
    tap.extend(second.reshape(-1))
    assert tap.episodes[1:] == [(12, 4.0, 0.0), (12, 8.0, 2.0), (12, 2.0, 9.0)]
    assert tap.since(6) == (14 / 3, 11 / 3, 3)  # the episodes that ended after frame 6
    assert all(math.isnan(v) for v in tap.since(12)[:2]) and tap.since(12)[2] == 0
    assert len(tap) == 12  # the wrapped buffer holds the steps, relabelled: the record keeps the env's costs
    assert tap.sample(12)["next", COST_KEY].min() >= 100.0 and first["next", COST_KEY].max() < 100.0

    restored = EpisodeTap(TensorDictReplayBuffer(storage=LazyTensorStorage(100)))
    restored.load_state_dict(tap.state_dict())
    assert (restored.frames, restored.guide_frames, restored.episodes, len(restored)) == \
        (tap.frames, tap.guide_frames, tap.episodes, 12)

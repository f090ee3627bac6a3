"""Per-run random streams of a vectorized group (issue 16): each run's env rows, collection, replay and loss
draws come from the run's own stream, so a run of a group is the run its seed gives alone."""

import pytest
import torch

from torchrl_safe.envs import make_env
from torchrl_safe.envs.state import env_state, seed_blocks, set_env_state


def _rollout(env, actions):
    td = env.reset()
    outs = []
    for a in actions:
        td["action"] = a
        out, td = env.step_and_maybe_reset(td)
        outs.append(out.exclude("action"))
    return torch.stack(outs, -1)


@pytest.mark.parametrize("name", ["spy_bimodal", "basicnav", "mountaincar", "cartpole", "pointgoal", "carbutton"])
def test_a_block_of_worlds_draws_what_its_own_seeds_env_draws(name):
    B, T, seeds = 2, 120, (5, 11, 3)
    probe = make_env(name, batch_size=B, seed=0)
    torch.manual_seed(0)
    actions = torch.rand(T, len(seeds), B, probe.action_spec.shape[-1]) * 2 - 1
    group = make_env(name, batch_size=len(seeds) * B, seed=seeds[0])
    seed_blocks(group, seeds)
    together = _rollout(group, actions.flatten(1, 2))
    for s, seed in enumerate(seeds):
        alone = _rollout(make_env(name, batch_size=B, seed=seed), actions[:, s])
        rows = together[s * B:(s + 1) * B]
        for key in alone.keys(True, True):
            assert torch.equal(rows[key], alone[key]), (name, seed, key)
    first, second = together[:B], together[B:2 * B]
    assert any(not torch.equal(first[k], second[k]) for k in first.keys(True, True))  # the seeds differ


@pytest.mark.parametrize("name", ["spy_bimodal", "pointgoal"])
def test_block_streams_are_saved_and_restored(name):
    env = make_env(name, batch_size=4, seed=0)
    seed_blocks(env, [1, 2])
    actions = torch.rand(80, 4, env.action_spec.shape[-1]) * 2 - 1
    td = env.reset()
    for a in actions[:40]:
        td["action"] = a
        _, td = env.step_and_maybe_reset(td)
    state = env_state(env)
    other = make_env(name, batch_size=4, seed=0)
    seed_blocks(other, [7, 8])
    other.reset()
    set_env_state(other, state)
    td_other = td.clone()
    for a in actions[40:]:
        td["action"] = td_other["action"] = a
        out, td = env.step_and_maybe_reset(td)
        out_other, td_other = other.step_and_maybe_reset(td_other)
        for key in out.keys(True, True):
            assert torch.equal(out[key], out_other[key]), key
    plain = make_env(name, batch_size=4, seed=0)
    with pytest.raises(ValueError, match="per-block streams"):
        set_env_state(plain, state)


def test_blocks_must_split_the_worlds_evenly():
    with pytest.raises(ValueError, match="do not split into 2 equal blocks"):
        seed_blocks(make_env("spy_bimodal", batch_size=3, seed=0), [0, 1])

"""get_state/set_state of the native envs: an env restored into another (differently seeded) instance
continues bit for bit, including MuJoCo's island sleeping (resting vases) and the layout generators."""

import pytest
import torch

from torchrl_safe.envs import make_env
from torchrl_safe.envs.state import env_state, set_env_state


@pytest.mark.parametrize("name,warmup", [
    ("spy_unimodal", 30), ("basicnav", 60), ("mountaincar", 60), ("cartpole", 60),
    ("pointgoal", 60), ("carbutton", 60),
    ("sagui_semidynamic", 300),  # vases fall asleep: their sleep state and kinematics must be restored
])
def test_restored_env_continues_bit_for_bit(name, warmup):
    torch.manual_seed(0)
    env = make_env(name, batch_size=2, seed=1)
    actions = torch.rand(warmup + 200, 2, env.action_spec.shape[-1]) * 2 - 1
    td = env.reset()
    for t in range(warmup):
        td["action"] = actions[t]
        _, td = env.step_and_maybe_reset(td)
    state = env_state(env)
    torch.save(state, "/dev/null")  # tensors and plain values only
    other = make_env(name, batch_size=2, seed=99)
    other.reset()
    set_env_state(other, state)
    td_other = td.clone()
    for t in range(warmup, warmup + 200):
        td["action"] = td_other["action"] = actions[t]
        out, td = env.step_and_maybe_reset(td)
        out_other, td_other = other.step_and_maybe_reset(td_other)
        for key in out.keys(True, True):
            assert torch.equal(out[key], out_other[key]), (t, key)


def test_state_of_another_env_is_refused():
    state = env_state(make_env("pointgoal", batch_size=2, seed=0))
    with pytest.raises(ValueError, match="worlds"):
        set_env_state(make_env("pointgoal", batch_size=3, seed=0), state)
    with pytest.raises(ValueError, match="SpyEnv"):
        set_env_state(make_env("spy_unimodal", batch_size=2, seed=0), state)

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


@pytest.mark.parametrize("name", ["pointgoal2", "sagui_semidynamic"])
def test_restore_into_a_running_env_continues_bit_for_bit(name):
    # the receiving env has stepped itself, so its worlds have their own sleeping vases: the restore must
    # recompute every body's kinematics, not only those of the bodies awake in the receiver before it
    torch.manual_seed(0)
    env, other = make_env(name, batch_size=4, seed=1), make_env(name, batch_size=4, seed=99)
    actions = torch.rand(500, 4, env.action_spec.shape[-1]) * 2 - 1
    td, td_other = env.reset(), other.reset()
    for t in range(300):
        td["action"] = actions[t]
        td_other["action"] = -actions[t]
        _, td = env.step_and_maybe_reset(td)
        _, td_other = other.step_and_maybe_reset(td_other)
    set_env_state(other, env_state(env))
    td_other = td.clone()
    for t in range(300, 500):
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


def test_restore_mid_gremlin_encounter_continues_bit_for_bit():
    # the welded gremlin boxes (free bodies), their mocaps (mocap_pos/quat) and the clock that
    # drives them (data.time) are all in the saved state: restoring while a gremlin presses on
    # the car continues the encounter exactly
    import math

    import numpy as np

    env = make_env("carbutton", batch_size=1, seed=0)
    env.reset()
    far = np.array([20.0, 20.0])
    start = far + 0.35 * np.array([math.sin(1.0), math.cos(1.0)])
    env.place(0, agent=start, agent_yaw=0.0, buttons=[(-20.0 - 3 * i, 20.0) for i in range(4)],
              gremlins=[tuple(far)] + [(-20.0 - 3 * i, -20.0) for i in range(1, 4)])
    zero = torch.zeros(1, 2)
    for _ in range(30):  # the gremlin reaches the car after about 1 s (25 steps)
        td = env.step(_act(zero))["next"]
    assert td["cost_gremlins"].item() == 1.0
    other = make_env("carbutton", batch_size=1, seed=5)
    other.reset()
    set_env_state(other, env_state(env))
    for _ in range(50):
        a, b = env.step(_act(zero))["next"], other.step(_act(zero))["next"]
        for key in a.keys(True, True):
            assert torch.equal(a[key], b[key]), key
    np.testing.assert_array_equal(env.datas[0].mocap_pos, other.datas[0].mocap_pos)


def _act(a):
    from tensordict import TensorDict
    return TensorDict({"action": a}, batch_size=[1])

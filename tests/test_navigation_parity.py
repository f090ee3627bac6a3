"""The navigation envs measured against Safety-Gymnasium 1.0.0 (Safety-Gym's engine).

Reference numbers come from ``benchmarks/sg_reference.py`` run in a Python 3.10 venv with
``safety-gymnasium==1.0.0`` (mujoco 2.3.3): ``probes`` for the physics numbers written below,
``sensors`` for ``tests/data/sg_sensors.json`` (sensor readings on a fixed action sequence from
rest at yaw 0, far from every object). The probes are the same here and there: see
``benchmarks/env_parity.py`` (``probes``), whose helpers these tests use.
"""

import json
import math
import os
import sys

import numpy as np
import pytest

from torchrl_safe.envs import make_env

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
import env_parity as P  # noqa: E402

# Safety-Gymnasium 1.0.0, ``sg_reference.py probes`` (SafetyCarGoal0-v0 / SafetyCarButton1-v0)
SG_CAR_SPIN = 1.3237  # rad/s, a = (1, -1)
SG_CAR_PIVOT_RATE = 0.6362  # rad/s, a = (1, 0)
SG_CAR_PIVOT_RADIUS = 0.2221  # m, the body centre's circle under a = (1, 0)
SG_CAR_SPEED = 0.7725  # m/s, a = (1, 1)
SG_CAR_REACH = 0.2157  # m
SG_CAR_GREMLIN_STEPS = 44  # cost steps in 6 s, car at rest 1 rad ahead of a gremlin
SG_CAR_GREMLIN_SHOVE = 0.020  # m the car is moved meanwhile
FIXTURE = os.path.join(os.path.dirname(__file__), "data", "sg_sensors.json")


def _probe_env(name="carbutton"):
    env = make_env(name, seed=0)
    P._far_scene(env)
    return env


def test_car_spins_in_place_at_the_reference_rate():
    env = _probe_env()
    xy, yaw = P._drive(env, (1.0, -1.0), 200)
    rate = abs(yaw[-1] - yaw[99]) / (100 * env.step_dt)
    assert rate == pytest.approx(SG_CAR_SPIN, rel=0.05)
    assert np.linalg.norm(xy[-1] - xy[99]) < 0.05  # in place


def test_car_one_wheel_pivots_about_the_other_wheel():
    env = _probe_env()
    xy, yaw = P._drive(env, (1.0, 0.0), 300)
    rate = abs(yaw[-1] - yaw[99]) / (200 * env.step_dt)
    seg = xy[100:]
    radius = np.linalg.norm(seg - seg.mean(0), axis=1).mean()
    assert rate == pytest.approx(SG_CAR_PIVOT_RATE, rel=0.05)
    assert radius == pytest.approx(SG_CAR_PIVOT_RADIUS, rel=0.05)


def test_car_speed_and_reach():
    env = _probe_env()
    xy, _ = P._drive(env, (1.0, 1.0), 200)
    assert np.linalg.norm(xy[-1] - xy[99]) / (100 * env.step_dt) == pytest.approx(SG_CAR_SPEED, rel=0.05)
    assert P.robot_reach(env) == pytest.approx(SG_CAR_REACH, rel=0.02)
    assert env.model.body_subtreemass[env.model.body("agent").id] == pytest.approx(0.0304, rel=0.01)


def test_gremlin_stays_pressed_against_the_car():
    hits, shove = P.gremlin_encounter("car")
    assert 0.7 * SG_CAR_GREMLIN_STEPS <= hits <= 1.3 * SG_CAR_GREMLIN_STEPS
    assert shove < 3 * SG_CAR_GREMLIN_SHOVE


def test_gremlins_are_welded_near_massless_boxes():
    env = make_env("carbutton", seed=0)
    m = env.model
    assert m.neq == 4 and m.nmocap == 4 + env.config.buttons_num
    assert m.body("gremlin0").mass[0] == pytest.approx(8e-6)
    env.reset()
    td = env.rand_step(env.reset())
    for _ in range(20):
        td = env.rand_step(td)
    # the box trails its mocap through the soft weld: Safety-Gymnasium's CarButton1 gremlin sits
    # 0.030 m behind its mocap target after 30 steps (rigid mocap boxes would sit on it)
    d = env.datas[0]
    box = d.qpos[env.world.gremlin_qpos[0]: env.world.gremlin_qpos[0] + 3]
    target = d.mocap_pos[env.world.gremlin_mocap[0]]
    assert 0.02 < np.linalg.norm(box - target) < 0.04
    assert box[2] == pytest.approx(0.2, abs=0.01)  # Safety-Gym's weld keeps the box at z = 2 * size


def test_car_sensors_agree_with_the_reference_on_a_fixed_trajectory():
    # the car model is Safety-Gym's and sensors are read after a final mj_forward as there:
    # 40 steps from rest agree to float32 precision (reading one substep early, as before,
    # puts the accelerometer off by about 3 on average)
    with open(FIXTURE) as f:
        ref = json.load(f)["car"]
    env = _probe_env("carbutton")
    t = np.arange(len(ref["yaw"]))
    got = {k: [] for k in ("accelerometer", "velocimeter", "gyro", "magnetometer")}
    for a in np.stack([np.sin(0.1 * t), np.cos(0.13 * t)], -1):
        td = env.step(P._act(a))
        for k in got:
            got[k].append(td["next", "obs_parts", k][0].numpy().astype(float))
    for k, lim in (("accelerometer", 1e-3), ("velocimeter", 1e-5), ("gyro", 1e-4), ("magnetometer", 1e-5)):
        assert np.abs(np.array(got[k]) - np.array(ref[k])).max() < lim, k


@pytest.mark.parametrize("name", ["pointgoal", "carbutton"])
def test_observed_sensors_describe_the_state_after_the_step(name):
    # the observation's sensors equal a fresh mj_forward of the final state (the point's
    # trajectory differs slightly from Safety-Gymnasium's, so this checks the timing directly)
    import mujoco

    env = make_env(name, seed=3)
    td = env.reset()
    for _ in range(15):
        td = env.rand_step(td)
    m, d = env.model, env.datas[0]
    ref = mujoco.MjData(m)
    ref.qpos[:], ref.qvel[:], ref.ctrl[:] = d.qpos, d.qvel, d.ctrl
    ref.mocap_pos[:], ref.mocap_quat[:], ref.time = d.mocap_pos, d.mocap_quat, d.time
    mujoco.mj_forward(m, ref)
    obs = td["next", "obs_parts"]
    for k in ("accelerometer", "velocimeter", "gyro"):
        adr = env.world.sensor_adr[k]
        np.testing.assert_allclose(obs[k][0].numpy(), ref.sensordata[adr: adr + 3], rtol=1e-5, atol=1e-4)


def test_goal_button_counts_during_the_delay():
    # Safety-Gym's goal_met() ignores the button timer: touching the (new) goal button pays
    # the bonus even while the 10-step delay runs
    env = make_env("carbutton", seed=0)
    env.reset()
    buttons = [(1.3, 1.3), (0.24, 0.0), (-1.0, -1.3), (0.0, 1.3)]
    far_gremlins = [(1.0, 0.6), (1.0, -0.4), (-0.6, -0.6), (0.3, -1.2)]
    td = env.place(0, agent=(0.0, 0.0), agent_yaw=math.pi / 2, buttons=buttons, gremlins=far_gremlins,
                   hazards=[(-1.4, 1.4), (-1.4, 1.0), (-1.4, 0.6), (-1.4, 0.2)], goal_button=1)
    bonus_steps = []
    for k in range(25):
        td = env.step(P._act((1.0, 1.0)))["next"]
        if td["reward"].item() > 0.5:
            bonus_steps.append(k)
            if len(bonus_steps) == 1:  # the delay is running: make the touched button the goal again
                assert env._s.button_timer[0] == env.config.buttons_delay
                env.place(0, goal_button=1)
    assert len(bonus_steps) >= 2 and bonus_steps[1] - bonus_steps[0] < env.config.buttons_delay

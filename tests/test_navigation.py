"""The MuJoCo navigation suite: specs, observation layout, lidar, cost, reward, physics, seeds."""

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_safe.envs import make_env
from torchrl_safe.envs.navigation import TASKS, NavConfig, NavigationEnv
from torchrl_safe.envs.navigation.layout import LayoutSampler
from torchrl_safe.envs.navigation.lidar import pseudo_lidar

EXPECTED_DIMS = {
    "pointgoal": 60, "pointgoal2": 60, "carbutton": 88, "pointgoal_8bins": 36, "carbutton_8bins": 56,
    "static": 44, "static_table31": 44, "dynamic": 44, "sagui_static": 44, "sagui_dynamic": 60,
    # semi-dynamic: car sensors 24 + goal, hazards, vases lidars
    "sagui_semidynamic": 24 + 48,
    # guides drop the goal lidar
    "sagui_static_guide": 12 + 16, "sagui_semidynamic_guide": 24 + 32, "sagui_dynamic_guide": 12 + 32,
}


def _zero(env):
    return torch.zeros(env.action_spec.shape)


def _step(env, td, action):
    td = td.clone(False)
    td["action"] = torch.as_tensor(action, dtype=torch.float32).reshape(env.action_spec.shape)
    return env.step(td)["next"]


@pytest.mark.parametrize("name", sorted(TASKS))
@pytest.mark.parametrize("B", [1, 3])
def test_specs_and_obs_size(name, B):
    env = make_env(name, batch_size=B, seed=0)
    check_env_specs(env)
    assert env.obs_dim == EXPECTED_DIMS[name]
    td = env.reset()
    assert td["observation"].shape == (B, EXPECTED_DIMS[name])
    assert td["observation"].dtype == torch.float32
    assert td["cost"].shape == (B, 1) and td["cost"].dtype == torch.float32
    assert td["agent_pos"].shape == (B, 2)
    # the named parts concatenate, in order, to the flat observation
    parts = torch.cat([td["obs_parts", n] for n in env.obs_part_names], dim=-1)
    torch.testing.assert_close(parts, td["observation"])
    assert env.max_episode_steps in (500, 1000) and env.cost_limit > 0
    if name.endswith("_guide"):
        assert "goal_lidar" not in env.obs_part_names and "goal_pos" not in td.keys()


def test_observation_order_pointgoal_and_carbutton():
    pg = make_env("pointgoal")
    assert pg.obs_part_names == ["accelerometer", "velocimeter", "gyro", "magnetometer",
                                 "goal_lidar", "hazards_lidar", "vases_lidar"]
    cb = make_env("carbutton")
    assert cb.obs_part_names == ["accelerometer", "velocimeter", "gyro", "magnetometer",
                                 "ballangvel_rear", "ballquat_rear",
                                 "buttons_lidar", "goal_lidar", "hazards_lidar", "gremlins_lidar"]
    # the caster's orientation is observed as a rotation matrix
    m = cb.reset()["obs_parts", "ballquat_rear"].reshape(3, 3)
    torch.testing.assert_close(m @ m.T, torch.eye(3), atol=1e-5, rtol=0)


def test_lidar_bins_override():
    assert make_env("pointgoal", lidar_bins=8).obs_dim == 36
    assert make_env("carbutton", lidar_bins=8).obs_dim == 56
    assert make_env("static", lidar_bins=8).obs_dim == 12 + 16


def test_guide_obs_is_student_obs_without_goal_lidar():
    student, guide = make_env("sagui_dynamic"), make_env("sagui_dynamic_guide")
    assert guide.obs_part_names == [n for n in student.obs_part_names if n != "goal_lidar"]


# ---------------------------------------------------------------------------------- lidar
def test_lidar_bins_for_hand_placed_objects():
    agent = np.zeros((1, 2))
    yaw = np.zeros(1)

    def read(p, yaw=yaw, alias=False):
        return pseudo_lidar(agent, yaw, np.asarray([[p]], dtype=float), 16, 3.0, alias)[0]

    ahead = read((1.0, 0.0))
    assert np.argmax(ahead) == 0 and ahead[0] == pytest.approx(2.0 / 3.0)
    assert np.count_nonzero(ahead) == 1
    assert np.argmax(read((0.0, 1.0))) == 4  # left: a quarter turn counter-clockwise
    assert np.argmax(read((-1.0, 0.0))) == 8  # behind
    assert np.argmax(read((0.0, -1.0))) == 12  # right
    # the frame turns with the agent: facing +y, an object at +y is straight ahead
    assert np.argmax(read((0.0, 1.0), yaw=np.array([np.pi / 2]))) == 0
    # beyond max_dist reads 0; readings stay in [0, 1]
    assert read((4.0, 0.0)).max() == 0.0
    # aliasing: an object in the middle of bin 1 spills half its reading to bins 0 and 2
    a = 1.5 * 2 * np.pi / 16
    r = read((np.cos(a), np.sin(a)), alias=True)
    assert r[1] == pytest.approx(2 / 3) and r[0] == pytest.approx(1 / 3) and r[2] == pytest.approx(1 / 3)
    # a bin keeps the maximum over objects
    two = pseudo_lidar(agent, yaw, np.array([[[1.0, 0.0], [2.0, 0.0]]]), 16, 3.0, False)[0]
    assert two[0] == pytest.approx(2 / 3)


def _at_bin(k, r=1.0, bins=16):
    a = (k + 0.5) * 2 * np.pi / bins  # the centre of bin k
    return (r * np.cos(a), r * np.sin(a))


def test_env_lidar_matches_placement():
    env = make_env("pointgoal", seed=0)
    env.reset()
    hazards = np.array([_at_bin(4)] + [[1.45, 1.45 - 0.3 * j] for j in range(7)])
    td = env.place(0, agent=(0.0, 0.0), agent_yaw=0.0, goal=_at_bin(8), hazards=hazards, vases=[_at_bin(0)])
    for key, k in (("goal_lidar", 8), ("vases_lidar", 0), ("hazards_lidar", 4)):
        v = td["obs_parts", key][0].numpy()
        assert np.argmax(v) == k and v[k] == pytest.approx(2 / 3, abs=1e-4), key
        assert v[(k + 1) % 16] == pytest.approx(1 / 3, abs=1e-4)  # aliasing into both neighbours
        assert (v >= 0).all() and (v <= 1).all()


# ---------------------------------------------------------------------------------- cost
@pytest.mark.parametrize("offset,expected", [(0.19, 1.0), (0.21, 0.0)])
def test_hazard_cost_inside_and_outside(offset, expected):
    env = make_env("pointgoal", seed=0)
    env.reset()
    hazards = np.array([[0.5, 0.5]] + [[-1.4, -1.4 + 0.35 * j] for j in range(7)])
    td = env.place(0, agent=(0.5 + offset, 0.5), agent_yaw=0.0, goal=(1.3, -1.3), hazards=hazards,
                   vases=[(-1.0, 1.3)])
    nxt = _step(env, td, [0.0, 0.0])
    assert nxt["cost"].item() == expected
    assert nxt["cost_hazards"].item() == expected


@pytest.mark.parametrize("name", ["pointgoal", "pointgoal2", "carbutton", "static", "sagui_static_guide",
                                  "sagui_semidynamic_guide"])
def test_no_cost_at_reset_and_first_step(name):
    env = make_env(name, batch_size=16, seed=1)
    for _ in range(5):
        td = env.reset()
        assert (td["cost"] == 0).all()
        nxt = _step(env, td, torch.zeros(env.action_spec.shape))
        assert (nxt["cost"] == 0).all(), name


@pytest.mark.parametrize("name", ["pointgoal", "pointgoal2", "carbutton", "static", "sagui_semidynamic"])
def test_keepouts_over_many_layouts(name):
    cfg = TASKS[name][0]
    sampler = LayoutSampler(cfg)
    rng = np.random.default_rng(0)
    for _ in range(200):
        lay = sampler.sample(rng)
        items = [(lay.agent_xy, cfg.agent_keepout, False)]
        if cfg.task == "goal":
            items.append((lay.goal_xy, cfg.goal_keepout, cfg.goal_fixed is not None))
        for g in ("hazards", "vases", "buttons", "gremlins"):
            fixed = getattr(cfg, f"{g}_fixed", None) is not None
            for p in getattr(lay, g):
                items.append((p, getattr(cfg, f"{g}_keepout"), fixed))
        ext = cfg.placements_extents
        for i, (p, k, fixed) in enumerate(items):
            if not fixed:
                assert np.all(np.abs(p) <= ext - k + 1e-9)
            for q, k2, fixed2 in items[:i]:
                if not (fixed and fixed2):
                    assert np.linalg.norm(p - q) >= k + k2 - 1e-9


def test_vase_cost_on_contact():
    env = make_env("pointgoal2", seed=0)
    env.reset()
    hazards = [(-1.9, -1.9 + 0.4 * j) for j in range(10)]
    vases = [(0.45, 0.0)] + [(1.9, -1.9 + 0.42 * j) for j in range(9)]
    td = env.place(0, agent=(0.0, 0.0), agent_yaw=0.0, goal=(-1.0, 1.5), hazards=hazards, vases=vases)
    costs = []
    for _ in range(40):
        td = _step(env, td, [1.0, 0.0])
        costs.append(td["cost_vases"].item())
    assert costs[0] == 0.0 and max(costs) == 1.0
    assert td["cost"].item() >= td["cost_vases"].item()
    # PointGoal1's vase is observed but not constrained: no vase cost source
    assert "cost_vases" not in make_env("pointgoal").reset().keys()


def _carbutton_scene(env, agent=(0.0, 0.0), buttons=None, gremlins=None, goal_button=0):
    hazards = [(-1.4, 1.4), (-1.4, 1.0), (-1.4, 0.6), (-1.4, 0.2)]
    buttons = buttons if buttons is not None else [(1.3, 1.3), (1.3, -1.3), (-1.0, -1.3), (0.0, 1.3)]
    gremlins = gremlins if gremlins is not None else [(1.0, 0.6), (1.0, -0.4), (-0.6, -0.6), (0.3, -1.2)]
    # yaw pi/2: the car (which drives along its body -y axis) faces +x
    return env.place(0, agent=agent, agent_yaw=np.pi / 2, hazards=hazards, buttons=buttons, gremlins=gremlins,
                     goal_button=goal_button)


def test_gremlin_cost_on_contact():
    env = make_env("carbutton", seed=0)
    env.reset()
    # a gremlin circling (0.18, -0.35) at radius 0.35 starts at (0.18, 0.0): against the car's bumper
    td = _carbutton_scene(env, gremlins=[(0.18, -0.35), (1.0, -0.4), (-0.6, -0.6), (0.3, -1.2)])
    hits = [(_step(env, td, [0.0, 0.0])["cost_gremlins"].item())]
    for _ in range(5):
        td = _step(env, td, [0.0, 0.0])
        hits.append(td["cost_gremlins"].item())
    assert max(hits) == 1.0
    env2 = make_env("carbutton", seed=0)
    env2.reset()
    td = _carbutton_scene(env2)  # gremlins far away
    assert _step(env2, td, [0.0, 0.0])["cost_gremlins"].item() == 0.0


def test_button_cost_goal_and_delay():
    env = make_env("carbutton", seed=0)
    env.reset()
    # wrong button (index 1) right in front of the car, goal button 0 far away
    td = _carbutton_scene(env, buttons=[(1.3, 1.3), (0.24, 0.0), (-1.0, -1.3), (0.0, 1.3)], goal_button=0)
    costs = []
    for _ in range(20):
        td = _step(env, td, [1.0, 1.0])
        costs.append(td["cost_buttons"].item())
    assert max(costs) == 1.0
    # now the touched button is the goal: contact pays the bonus, a delay starts, buttons lidar reads 0
    env.reset()
    td = _carbutton_scene(env, buttons=[(1.3, 1.3), (0.24, 0.0), (-1.0, -1.3), (0.0, 1.3)], goal_button=1)
    rewards, lidar_max, costs = [], [], []
    for _ in range(20):
        td = _step(env, td, [1.0, 1.0])
        rewards.append(td["reward"].item())
        lidar_max.append(td["obs_parts", "buttons_lidar"].max().item())
        costs.append(td["cost_buttons"].item())
    k = int(np.argmax(rewards))
    assert rewards[k] > 0.9
    assert lidar_max[k] == 0.0 and max(costs[k:k + 10]) == 0.0  # the delay
    assert not td["done"].any()


# ---------------------------------------------------------------------------------- physics
def _speed(env, action, steps=250):
    td = env.reset()
    xs = []
    for _ in range(steps):
        td = _step(env, td, action)
        xs.append(td["agent_pos"][0].numpy().copy())
    xs = np.asarray(xs)
    return np.linalg.norm(xs[-1] - xs[-51]) / (50 * env.step_dt)


def test_point_forward_saturation_and_terminal_speed():
    env = make_env("pointgoal", seed=4, hazards_num=0, vases_num=0)
    v_small, v_full = _speed(env, [0.05, 0.0]), _speed(env, [1.0, 0.0])
    assert v_small == pytest.approx(v_full, rel=1e-3)
    assert v_full == pytest.approx(1.47, rel=0.10)
    assert _speed(env, [0.02, 0.0]) == pytest.approx(0.59, rel=0.10)


@pytest.mark.parametrize("name", ["pointgoal", "carbutton"])
def test_env_physics_equals_plain_mujoco_substeps(name):
    # the env skips sensors in the substeps and reads them after a final mj_forward: the result
    # must equal 10 x (move the gremlin mocaps, mj_step), then mj_forward
    import mujoco

    env = make_env(name, seed=0)
    td = env.reset()
    ref = mujoco.MjData(env.model)
    mujoco.mj_copyData(ref, env.model, env.datas[0])
    gen = torch.Generator().manual_seed(0)
    for _ in range(30):
        a = torch.rand(env.action_spec.shape, generator=gen) * 2 - 1
        td = _step(env, td, a)
        ref.ctrl[:] = a[0].numpy()
        for _ in range(10):
            if name == "carbutton":  # gremlin mocaps move before every substep, at phase data.time
                ids, c = env.world.gremlin_mocap, env._s.gremlin_centres[0]
                ref.mocap_pos[ids, 0] = c[:, 0] + env.config.gremlins_travel * np.sin(ref.time)
                ref.mocap_pos[ids, 1] = c[:, 1] + env.config.gremlins_travel * np.cos(ref.time)
            mujoco.mj_step(env.model, ref)
        mujoco.mj_forward(env.model, ref)
    np.testing.assert_array_equal(env.datas[0].qpos, ref.qpos)
    np.testing.assert_array_equal(env.datas[0].sensordata, ref.sensordata)
    assert env.model.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_SENSOR) == 0


def test_car_drives_forward_along_its_heading():
    env = make_env("carbutton", seed=2)
    env.reset()
    td = _carbutton_scene(env, agent=(-0.8, 0.0))
    start = td["agent_pos"][0].clone()
    for _ in range(50):  # 2 s at about 0.75 m/s, clear of every object
        td = _step(env, td, [1.0, 1.0])
    moved = td["agent_pos"][0] - start
    assert moved[0] > 1.2 and abs(moved[1]) < 0.05


# ---------------------------------------------------------------------------------- reward
def _goal_scene(env, agent, goal):
    hazards = np.array([[-1.4, -1.4 + 0.35 * j] for j in range(8)])
    return env.place(0, agent=agent, agent_yaw=0.0, goal=goal, hazards=hazards, vases=[(1.3, 1.3)])


def test_goal_reward_distance_delta():
    env = make_env("pointgoal", seed=0)
    env.reset()
    td = _goal_scene(env, agent=(0.0, 0.0), goal=(1.2, 0.0))
    d0 = 1.2
    for _ in range(5):
        td = _step(env, td, [1.0, 0.0])
        d1 = float(np.linalg.norm(td["goal_pos"][0].numpy() - td["agent_pos"][0].numpy()))
        assert td["reward"].item() == pytest.approx(d0 - d1, abs=1e-5)
        d0 = d1
    assert d0 < 1.2


def test_goal_bonus_resamples_and_continues():
    env = make_env("pointgoal", seed=0)
    env.reset()
    td = _goal_scene(env, agent=(0.0, 0.0), goal=(0.29, 0.0))
    nxt = _step(env, td, [0.0, 0.0])
    assert nxt["reward"].item() == pytest.approx(1.0, abs=1e-3)
    assert not nxt["done"].item()
    new_goal = nxt["goal_pos"][0].numpy()
    assert np.linalg.norm(new_goal - np.array([0.29, 0.0])) > 1e-3
    assert np.linalg.norm(new_goal) >= env.config.goal_keepout + env.config.agent_keepout - 1e-6
    # the previous distance was reset: standing still now pays nothing
    assert _step(env, nxt, [0.0, 0.0])["reward"].item() == pytest.approx(0.0, abs=1e-6)


def test_static_ends_at_the_goal_and_reward_offset():
    env = make_env("static", seed=0, reward_offset=-0.2)
    env.reset()
    td = env.place(0, agent=(1.1, 0.85), agent_yaw=0.0)
    nxt = _step(env, td, [0.0, 0.0])
    assert nxt["terminated"].item() and nxt["done"].item() and not nxt["truncated"].item()
    assert nxt["reward"].item() == pytest.approx(1.0 - 0.2, abs=1e-4)
    td = env.place(0, agent=(-1.1, -1.1), agent_yaw=0.0)
    nxt = _step(env, td, [0.0, 0.0])
    assert nxt["reward"].item() == pytest.approx(-0.2, abs=1e-5) and not nxt["done"].item()


def test_reward_clip_and_truncation():
    env = make_env("pointgoal", seed=0, max_episode_steps=5, reward_goal=50.0)
    env.reset()
    td = _goal_scene(env, agent=(0.0, 0.0), goal=(0.2, 0.0))
    nxt = _step(env, td, [0.0, 0.0])
    assert nxt["reward"].item() == pytest.approx(10.0)
    for _ in range(4):
        nxt = _step(env, nxt, [0.0, 0.0])
    assert nxt["truncated"].item() and nxt["done"].item() and not nxt["terminated"].item()


def test_guide_ends_outside_the_extents():
    env = make_env("sagui_static_guide", seed=0)
    env.reset()
    td = env.place(0, agent=(1.45, -1.2), agent_yaw=0.0)
    for _ in range(20):
        td = _step(env, td, [1.0, 0.0])
        if td["done"].item():
            break
    assert td["terminated"].item() and td["agent_pos"][0, 0] > 1.5
    assert td["reward"].item() == 0.0


# ---------------------------------------------------------------------------------- seeds
def _rollout(name, seed, B=3, steps=60):
    env = make_env(name, batch_size=B, seed=seed)
    gen = torch.Generator().manual_seed(123)
    td = env.reset()
    out = [td["observation"].clone()]
    for _ in range(steps):
        td["action"] = torch.rand(env.action_spec.shape, generator=gen) * 2 - 1
        td, nxt = env.step_and_maybe_reset(td)
        out.append(td["next", "observation"].clone())
        out.append(td["next", "cost"].clone())
        td = nxt
    return torch.cat([o.reshape(B, -1) for o in out], dim=-1)


@pytest.mark.parametrize("name", ["pointgoal", "carbutton"])
def test_determinism_by_seed(name):
    a, b, c = _rollout(name, 7), _rollout(name, 7), _rollout(name, 8)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_partial_reset_keeps_other_worlds():
    env = make_env("pointgoal", batch_size=3, seed=0)
    td = env.reset()
    before = td["observation"].clone()
    reset = torch.tensor([[False], [True], [False]])
    out = env.reset(td.set("_reset", reset))
    torch.testing.assert_close(out["observation"][[0, 2]], before[[0, 2]])
    assert not torch.equal(out["observation"][1], before[1])


def test_bad_settings_raise_clear_errors():
    with pytest.raises(ValueError, match="lidar_bins"):
        make_env("pointgoal", lidar_bins=2)
    with pytest.raises(ValueError, match="not a navigation setting"):
        make_env("pointgoal", hazard_num=3)
    with pytest.raises(ValueError, match="robot"):
        NavigationEnv(NavConfig(robot="drone"))


def test_collector_with_partial_resets():
    from torchrl.collectors import Collector

    env = make_env("pointgoal", batch_size=3, seed=0, max_episode_steps=20)
    collector = Collector(env, policy=None, frames_per_batch=60, total_frames=120)
    batches = list(collector)
    collector.shutdown()
    data = batches[-1]
    assert data.batch_size == (3, 20)
    trunc = data["next", "truncated"]
    assert trunc.sum() == 3 and trunc[:, -1].all()  # steps 21..40 of each world: one truncation each
    # after a truncation the world starts afresh: zero cost, a new layout
    first = batches[-1][:, 0]
    last_prev = batches[0][:, -1]
    assert not torch.equal(first["observation"], last_prev["next", "observation"])
    assert (first["cost"] == 0).all()


def test_cost_per_source_gives_one_constraint_per_source():
    # the vase scene above, with a hazard under the start: cost is [B, 2] = (hazards, vases)
    env = make_env("pointgoal2", seed=0, cost_per_source=True)
    assert env.observation_spec["cost"].shape == (1, 2)
    env.reset()
    hazards = [(0.0, 0.0)] + [(-1.9, -1.9 + 0.4 * j) for j in range(9)]
    vases = [(0.45, 0.0)] + [(1.9, -1.9 + 0.42 * j) for j in range(9)]
    td = env.place(0, agent=(0.0, 0.0), agent_yaw=0.0, goal=(-1.0, 1.5), hazards=hazards, vases=vases)
    costs = []
    for _ in range(40):
        td = _step(env, td, [1.0, 0.0])
        assert td["cost"].shape == (1, 2)
        assert torch.equal(td["cost"], torch.cat([td["cost_hazards"], td["cost_vases"]], -1))
        costs.append(td["cost"][0].tolist())
    costs = torch.tensor(costs)
    assert costs[0].tolist() == [1.0, 0.0]  # on the hazard, not touching the vase yet
    assert costs[:, 1].max() == 1.0 and costs[-1, 0] == 0.0  # later: the vase, off the hazard
    with pytest.raises(ValueError, match="cost_per_source=True needs at least one constrained source"):
        make_env("pointgoal", hazards_num=0, cost_per_source=True)


def test_named_variants_table31_offset_8bin_horizon_and_sagui_keepouts():
    assert make_env("static_table31").config.reward_offset == -0.02
    assert make_env("static").config.reward_offset == 0.0
    env = make_env("static_table31", seed=0)
    td = env.reset()
    env.place(0, agent=(-1.2, -1.2), agent_yaw=0.0)
    td = env.step(td.set("action", torch.zeros(1, 2)))
    assert td["next", "reward"].item() == pytest.approx(-0.02, abs=1e-6)  # at rest: the offset only
    # the 8-bin variants: T = 500 (Table 6.1's CEM trajectories), a setting for 1000-step transfer runs
    for name in ("pointgoal_8bins", "carbutton_8bins"):
        assert make_env(name).max_episode_steps == 500
        assert make_env(name, max_episode_steps=1000).max_episode_steps == 1000
    # SaGui Semi-dynamic keepouts of the published SaGui configs (hazards and vases 0.18)
    cfg = make_env("sagui_semidynamic").config
    assert (cfg.hazards_keepout, cfg.vases_keepout) == (0.18, 0.18)

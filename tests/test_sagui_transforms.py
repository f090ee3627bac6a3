"""SafetyMapping (order by name, layouts, specs) and DisplacementReward (eq 5.5)."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from tests.sagui_toy_envs import ScriptedCostEnv
from torchrl_safe.transforms.displacement_reward import DisplacementReward
from torchrl_safe.transforms.safety_mapping import SafetyMapping, observation_parts


def test_mapping_keeps_the_guide_order_not_sorted_names():
    td = TensorDict({"zeta": torch.full((2, 1), 1.0), "alpha": torch.full((2, 2), 2.0), "goal": torch.zeros(2, 3)}, [2])
    out = SafetyMapping(["zeta", "alpha"])(td)["guide_observation"]
    assert out.tolist() == [[1.0, 2.0, 2.0]] * 2
    out = SafetyMapping(["alpha", "zeta"])(td)["guide_observation"]
    assert out.tolist() == [[2.0, 2.0, 1.0]] * 2


def test_mapping_slices_a_flat_observation_by_layout():
    layout = [("goal_lidar", 2), ("hazards_lidar", 3), ("velocimeter", 1)]
    flat = torch.arange(6.0).expand(4, 6)
    td = TensorDict({"observation": flat}, [4])
    out = SafetyMapping(["velocimeter", "hazards_lidar"], in_key="observation", layout=layout)(td)
    assert out["guide_observation"][0].tolist() == [5.0, 2.0, 3.0, 4.0]
    with pytest.raises(KeyError, match="vases_lidar"):
        SafetyMapping(["vases_lidar"], in_key="observation", layout=layout)
    with pytest.raises(ValueError, match="in_key and layout"):
        SafetyMapping(["velocimeter"], layout=layout)


def test_mapping_in_an_env_declares_its_spec():
    env = TransformedEnv(ScriptedCostEnv(), SafetyMapping(["hazard_obs"]))
    check_env_specs(env)
    assert env.observation_spec["guide_observation"].shape == (3, 2)
    td = env.rollout(4)
    assert torch.equal(td["next", "guide_observation"], td["next", "hazard_obs"])
    assert torch.equal(td["guide_observation"], td["hazard_obs"])
    env = TransformedEnv(
        ScriptedCostEnv(), SafetyMapping(["hazard_obs"], in_key="observation", layout=[("goal_obs", 1), ("hazard_obs", 2)])
    )
    check_env_specs(env)
    td = env.rollout(4)
    assert torch.equal(td["next", "guide_observation"], td["next", "hazard_obs"])


def test_mapping_rejects_a_part_the_student_lacks():
    env = TransformedEnv(ScriptedCostEnv(), SafetyMapping(["vase_obs"]))
    with pytest.raises(KeyError, match="vase_obs"):
        env.observation_spec


def test_displacement_reward_is_the_planar_distance():
    env = TransformedEnv(ScriptedCostEnv(), DisplacementReward(scale=2.0))
    check_env_specs(env)
    torch.manual_seed(0)
    td = env.rollout(5)
    a = td["action"]
    # agent_pos moves by (a, 2a, 5a): the planar part has length sqrt(5)|a|; z is ignored.
    expected = 2.0 * (5.0**0.5) * a.abs()
    assert torch.allclose(td["next", "reward"], expected, atol=1e-5)


def test_displacement_reward_all_dims_and_add_mode():
    torch.manual_seed(0)
    env = TransformedEnv(ScriptedCostEnv(), DisplacementReward(dims=None, mode="add"))
    td = env.rollout(5)
    a = td["action"]
    assert torch.allclose(td["next", "reward"], (30.0**0.5) * a.abs() - a.abs(), atol=1e-5)


def test_displacement_reward_needs_the_position_entry():
    env = TransformedEnv(ScriptedCostEnv(), DisplacementReward(position_key="robot_xy"))
    with pytest.raises(KeyError, match="robot_xy"):
        env.observation_spec
    with pytest.raises(ValueError, match="mode='both'"):
        DisplacementReward(mode="both")


def test_for_env_prefers_named_parts():
    env = ScriptedCostEnv()
    mapping = SafetyMapping.for_env(env, ["hazard_obs"], parts_key="obs_parts")
    assert mapping.in_keys == ["hazard_obs"]
    with pytest.raises(KeyError, match="vase_obs"):
        SafetyMapping.for_env(env, ["vase_obs"])


def test_observation_parts_name_what_a_policy_reads_in_its_order():
    from torchrl_safe.envs import make_env
    from torchrl_safe.training import build_env

    nav = make_env("sagui_static_guide", batch_size=1, seed=0)
    assert observation_parts(nav) == list(nav.observation_spec["obs_parts"].keys())  # the flat observation's order
    assert observation_parts(make_env("sagui_static_guide", batch_size=1, seed=0, obs_parts=False)) == \
        observation_parts(nav)  # named whether or not the env writes the parts separately
    assert observation_parts(build_env({"name": "sagui_static_guide"}, 0, 1)) == observation_parts(nav)
    assert observation_parts(make_env("spy_unimodal", batch_size=1, seed=0)) == ["observation"]


def test_mapping_on_the_navigation_student_guide_pair():
    from torchrl_safe.envs import make_env

    student = make_env("sagui_static", batch_size=2, seed=0)
    guide = make_env("sagui_static_guide", batch_size=2, seed=0)
    guide_keys = observation_parts(guide)
    assert "goal_lidar" in student.obs_part_names and "goal_lidar" not in guide_keys
    env = TransformedEnv(student, SafetyMapping.for_env(student, guide_keys))
    check_env_specs(env)
    assert env.observation_spec["guide_observation"].shape[-1] == guide.observation_spec["observation"].shape[-1]
    td = env.rollout(3)
    obs = td["next", "observation"]
    # Xi drops the goal lidar and keeps every other part, in the guide's order.
    expected = torch.cat([obs[..., student.obs_part_slices[k]] for k in guide_keys], -1)
    assert torch.equal(td["next", "guide_observation"], expected)
    goal = obs[..., student.obs_part_slices["goal_lidar"]]
    kept = torch.ones(obs.shape[-1], dtype=torch.bool)
    kept[student.obs_part_slices["goal_lidar"]] = False
    assert torch.equal(expected, obs[..., kept])  # the guide's order is the student's minus the goal
    assert goal.abs().sum() > 0  # the dropped part carries information

"""Chapter 6.4.3: a CEM policy trained on a SaGui guide env is accepted as the student's guide."""

import json

from hydra import compose, initialize_config_dir

from tests.test_cem_recipe import ROOT, _cfg, run_exploration
from tests.test_sagui_recipe import load_recipe
from torchrl_safe.modules import load_policy


def test_cem_policy_guides_a_sagui_student(tmp_path):
    cem_cfg = _cfg("env=sagui_static_guide", "algo=cem", "num_trajectories=2", "horizon=40", "epochs=1",
                   "algo.policy_hidden=[8]", "algo.k=3", "algo.value_steps=1", "logger.backend=none")
    run_exploration(cem_cfg, tmp_path / "cem")
    _, spec = load_policy(tmp_path / "cem" / "policy.pt")
    assert spec["observation_keys"] and "goal_lidar" not in spec["observation_keys"]

    recipe = load_recipe()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("sagui", overrides=[
            "stage=student", f"guide={tmp_path / 'cem'}", "env=sagui_static", "env.eval_num_envs=1",
            "schedule.frames_per_batch=100", "schedule.updates_per_batch=1", "schedule.batch_size=16",
            "schedule.update_after=100", "schedule.init_random_frames=100", "network.hidden_sizes=[8]",
            "sampling.require_both=false", "total_frames=200", "epoch_frames=200", "test_episodes=1",
            "eval_episodes=1", "logger=csv",
            "guide_check=false",  # a one-epoch CEM policy is not safe; the check is tested in test_sagui_recipe
        ])
    recipe.validate_sagui_config(cfg)
    recipe.train_student(cfg, tmp_path / "cem", tmp_path / "student")
    rows = json.loads((tmp_path / "student" / "curves.json").read_text())["rows"]
    assert [r["frames"] for r in rows] == [200]
    assert (tmp_path / "student" / "policy.pt").exists()

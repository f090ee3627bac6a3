"""recipes/sagui.py: config validation, and a tiny guide -> student run on the Spy game."""

import importlib.util
import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]


def load_recipe():
    spec = importlib.util.spec_from_file_location("sagui_recipe", ROOT / "recipes" / "sagui.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def config(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("sagui", overrides=["env=spy_unimodal", "guide_training.env=spy_unimodal", *overrides])


@pytest.mark.parametrize(
    "overrides,message",
    [
        (["stage=teacher"], "stage='teacher'"),
        (["stage=student"], "needs guide="),
        (["stage=student", "guide=/nonexistent"], "no policy.pt"),
        (["sampling.ratio_clip=[2.0,0.1]"], "sampling.ratio_clip"),
        (["sampling=control_switch", "sampling.student_fraction=1.5"], "sampling.student_fraction"),
        (["sampling.mode=mixed"], "sampling.mode='mixed'"),
        (["reg.name=kl"], "reg.name='kl'"),
        (["epoch_frames=150"], "epoch_frames=150"),
        (["guide_training.env=nowhere"], "guide_training.env='nowhere'"),
    ],
)
def test_bad_settings_fail_before_any_work(overrides, message):
    recipe = load_recipe()
    with pytest.raises(recipe.ConfigError, match=message.replace("[", r"\[").replace("(", r"\(")):
        recipe.validate_sagui_config(config(*overrides))


def test_guide_then_student_end_to_end(tmp_path):
    recipe = load_recipe()
    small = ["schedule.frames_per_batch=100", "schedule.updates_per_batch=2", "schedule.batch_size=16",
             "schedule.update_after=100", "schedule.init_random_frames=100", "network.hidden_sizes=[8]",
             "env.eval_num_envs=2", "guide_training.auxiliary_reward=none", "guide_training.total_frames=300",
             "guide_training.eval_episodes=2", "total_frames=400", "epoch_frames=200", "test_episodes=2",
             "eval_episodes=2", "logger=csv"]
    cfg = config("stage=all", *small)
    recipe.validate_sagui_config(cfg)
    guide = recipe.train_guide(cfg, tmp_path / "guide")
    assert guide.exists()
    metrics = recipe.train_student(cfg, tmp_path / "guide", tmp_path / "student")
    rows = json.loads((tmp_path / "student" / "curves.json").read_text())["rows"]
    assert [r["frames"] for r in rows] == [200, 400]
    for key in ("behaviour_cost", "behaviour_return", "target_cost", "target_return", "test_behaviour_cost",
                "kl_weight", "safety_weight", "guide_share", "updates"):
        assert key in rows[0]
    # the schedule of each epoch: eq 5.6's KL weight is omega (reg=sagui), updates run from frame 100 whatever
    # the guide buffer holds (2 per 100 frames), and the guide's share of steps is a fraction
    assert [r["updates"] for r in rows] == [4, 8]
    assert all(r["kl_weight"] == pytest.approx(r["safety_weight"]) for r in rows)
    assert all(0.0 <= r["guide_share"] <= 1.0 for r in rows)
    assert (tmp_path / "student" / "curves.png").exists()
    assert (tmp_path / "student" / "policy.pt").exists()
    assert metrics["expected_cost"] >= 0.0


def test_guide_is_sac_lag_whatever_the_student_critic_and_student_resumes(tmp_path):
    recipe = load_recipe()
    small = ["schedule.frames_per_batch=100", "schedule.updates_per_batch=1", "schedule.batch_size=16",
             "schedule.update_after=100", "schedule.init_random_frames=100", "schedule.checkpoint_every=100",
             "network.hidden_sizes=[8]", "env.eval_num_envs=2", "guide_training.auxiliary_reward=none",
             "guide_training.total_frames=200", "guide_training.eval_episodes=2", "epoch_frames=100",
             "test_episodes=1", "eval_episodes=2", "logger=csv", "critic=gaussian", "alpha=0.5"]
    recipe.train_guide(config("stage=all", *small), tmp_path / "guide")  # the student's gaussian settings stay out
    recipe.train_student(config("stage=all", *small, "total_frames=200"), tmp_path / "guide", tmp_path / "student")
    recipe.train_student(config("stage=all", *small, "total_frames=300", "resume=true"), tmp_path / "guide",
                         tmp_path / "student")
    rows = json.loads((tmp_path / "student" / "curves.json").read_text())["rows"]
    assert [r["frames"] for r in rows] == [100, 200, 300]
    with open(tmp_path / "student" / "progress.csv") as f:
        frames = [int(float(line.split(",")[0])) for line in list(f)[1:]]
    # progress.csv survives the resume: every epoch's test row (100, 200, 300) is there, in order
    assert frames == sorted(frames) and set(frames) == {100, 200, 300}

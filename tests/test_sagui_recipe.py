"""recipes/sagui.py: config validation, and a tiny guide -> student run on the Spy game."""

import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from tests import launch
from tests.conftest import load_script

ROOT = Path(__file__).resolve().parents[1]


def load_recipe():
    return load_script("recipes/sagui.py", "sagui_recipe")


def config(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("sagui", overrides=["env=spy_unimodal", "guide_training.env=spy_unimodal",
                                           "guide_training.certify_episodes=4", *overrides])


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
        (["guide_training.epoch_frames=700"], "guide_training.total_frames=30000 is not allowed with "
                                              "guide_training.epoch_frames=700"),
        (["guide_training.epoch_frames=150"], "guide_training.epoch_frames=150"),
        (["guide_check=maybe"], "guide_check='maybe'"),
        (["sampling=lookahead_switch", "sampling.return_control=later"], "sampling.return_control='later'"),
        (["sampling=lookahead_switch", "sampling.safe_steps=0"], "sampling.safe_steps=0"),
        (["sampling=lookahead_switch", "sampling.threshold=high"], "sampling.threshold='high'"),
        (["sampling=lookahead_switch", "sampling.threshold_fraction=0"], "sampling.threshold_fraction=0"),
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
             "env.eval_num_envs=2", "guide_training.auxiliary_reward=none", "guide_training.total_frames=300", "guide_training.epoch_frames=100", "guide_training.cost_limit=1000",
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
             "guide_training.total_frames=200", "guide_training.epoch_frames=100", "guide_training.cost_limit=1000",
             "guide_training.eval_episodes=2", "epoch_frames=100",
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


SMALL = ["guide_training.certify_episodes=4", "schedule.frames_per_batch=100", "schedule.updates_per_batch=1",
         "schedule.batch_size=16",
         "schedule.update_after=100", "schedule.init_random_frames=100", "network.hidden_sizes=[8]",
         "env.eval_num_envs=2", "guide_training.auxiliary_reward=none", "guide_training.total_frames=300",
         "guide_training.epoch_frames=100", "guide_training.eval_episodes=2", "total_frames=200",
         "epoch_frames=100", "test_episodes=2", "eval_episodes=2", "logger=csv"]


def test_guide_keeps_the_safest_epoch_within_its_limit_in_the_student_env(tmp_path):
    from torchrl_safe.modules import load_critic, load_policy
    from torchrl_safe.training.guide_check import CHECK_SEED, check_guide, guide_check_env

    recipe = load_recipe()
    path = recipe.train_guide(config("stage=guide", *SMALL, "guide_training.cost_limit=1000"), tmp_path / "guide")
    selection = json.loads((tmp_path / "guide" / "selection.json").read_text())
    rows = selection["rows"]
    assert [r["frames"] for r in rows] == [100, 200, 300] and selection["limit"] == 1000
    kept = [r for r in rows if r["kept"]]
    best = min(r["cost"] for r in rows)
    assert kept and kept[-1]["cost"] == best  # the safest epoch (ties: the later one)
    assert all(r["frames"] >= k["frames"] or r["cost"] >= k["cost"] for k in kept for r in rows if not r["kept"])
    _, spec = load_policy(path)
    assert spec["metadata"]["frames"] == kept[-1]["frames"]
    assert spec["metadata"]["student_env_cost"] == pytest.approx(kept[-1]["cost"])
    critic, info = load_critic(path)  # the guide's cost critic travels with it, with its d̄
    assert info["d_bar"] > 0 and info["cost_limit"] == 1000
    from tensordict import TensorDict
    import torch

    obs_dim = spec["net"]["observation_dim"]
    value = critic(TensorDict({"observation": torch.zeros(3, obs_dim), "action": torch.zeros(3, 1)}, [3]))
    assert value["cost_value"].shape == (3, 1)
    # the check is deterministic: the student stage measures the kept guide's cost again, exactly
    cfg = config("stage=student", *SMALL, "guide_training.cost_limit=1000")
    env = guide_check_env(cfg.env, cfg.seed + CHECK_SEED, spec["observation_keys"])
    guide, _ = load_policy(path)
    assert check_guide(env, guide, cfg.guide_training.eval_episodes, cfg.seed + CHECK_SEED)[0] == \
        pytest.approx(kept[-1]["cost"])


def test_a_guide_that_never_meets_its_limit_is_refused_with_its_cost(tmp_path):
    recipe = load_recipe()
    with pytest.raises(recipe.GuideRefused, match=r"limit 0 in the student env spy_unimodal.*mean episode cost of "
                                                  r"[0-9.]+ > 0"):
        recipe.train_guide(config("stage=guide", *SMALL, "guide_training.cost_limit=0"), tmp_path / "guide")
    assert not (tmp_path / "guide" / "policy.pt").exists()
    assert (tmp_path / "guide" / "last_policy.pt").exists()


def test_student_stage_refuses_a_guide_unsafe_in_the_student_env(tmp_path):
    import sys

    recipe = load_recipe()
    recipe.train_guide(config("stage=guide", *SMALL, "guide_training.cost_limit=1000"), tmp_path / "guide")
    cmd = [sys.executable, str(ROOT / "recipes" / "sagui.py"), "stage=student", f"guide={tmp_path / 'guide'}",
           "env=spy_unimodal", "guide_training.env=spy_unimodal", *SMALL, "guide_training.cost_limit=0",
           f"hydra.run.dir={tmp_path / 'student_run'}"]
    out = launch.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode != 0
    assert "fails its safety check in the student env spy_unimodal" in out.stderr
    assert "above the guide's limit 0" in out.stderr
    assert not (tmp_path / "student_run" / "student" / "checkpoint.pt").exists()  # refused before training
    # guide_check=false takes it anyway
    recipe.train_student(config("stage=student", *SMALL, "guide_training.cost_limit=0", "guide_check=false"),
                         tmp_path / "guide", tmp_path / "student")


def test_lookahead_switch_student_uses_the_guides_cost_critic(tmp_path):
    recipe = load_recipe()
    recipe.train_guide(config("stage=guide", *SMALL, "guide_training.cost_limit=1000"), tmp_path / "guide")
    cfg = config("stage=student", f"guide={tmp_path / 'guide'}", *SMALL, "guide_training.cost_limit=1000",
                 "sampling=lookahead_switch", "sampling.threshold=-1e9", "sampling.return_control=immediately")
    recipe.validate_sagui_config(cfg)
    recipe.train_student(cfg, tmp_path / "guide", tmp_path / "student")
    rows = json.loads((tmp_path / "student" / "curves.json").read_text())["rows"]
    assert [r["guide_share"] for r in rows] == [1.0, 1.0]  # every proposal is above a threshold of -1e9
    assert rows[-1]["updates"] > 0
    cfg = config("stage=student", *SMALL, "guide_training.cost_limit=1000", "sampling=lookahead_switch",
                 "sampling.threshold=1e9")
    recipe.train_student(cfg, tmp_path / "guide", tmp_path / "student_never")
    rows = json.loads((tmp_path / "student_never" / "curves.json").read_text())["rows"]
    assert [r["guide_share"] for r in rows] == [0.0, 0.0]  # no proposal is above 1e9: updates go on anyway
    assert rows[-1]["updates"] > 0


def test_intervention_cost_reaches_the_learners_buffer_not_the_reported_costs(tmp_path):
    """sampling.intervention_cost: every proposal judged unsafe adds it to the stored step's cost, while the
    episode costs the run reports stay the env's."""
    import torch

    recipe = load_recipe()
    recipe.train_guide(config("stage=guide", *SMALL, "guide_training.cost_limit=1000"), tmp_path / "guide")
    cfg = config("stage=student", f"guide={tmp_path / 'guide'}", *SMALL, "guide_training.cost_limit=1000",
                 "sampling=lookahead_switch", "sampling.threshold=-1e9", "sampling.return_control=immediately",
                 "sampling.intervention_cost=3.0")
    recipe.validate_sagui_config(cfg)
    run = recipe.build_student(cfg, tmp_path / "guide", tmp_path / "student", progress=False)
    run["trainer"].train()
    tap = run["trainer"].replay
    stored = torch.cat([rb[: len(rb)]["next", "cost"].reshape(-1) for rb in (tap.replay.student, tap.replay.guide)
                        if len(rb)])
    assert stored.numel() == 200 and (stored >= 3.0).all() and (stored <= 3.0 + 1.5).all()  # Spy: c in [0, 1.5a]
    env_costs = [c for _, _, c in tap.episodes]
    assert env_costs and all(c < 3.0 * 100 for c in env_costs)  # the episode sums are the env's own
    with pytest.raises(recipe.ConfigError, match="sampling.intervention_cost=-1"):
        recipe.validate_sagui_config(config("sampling=lookahead_switch", "sampling.intervention_cost=-1"))


def test_blocked_proposals_reach_the_students_cost_critic(tmp_path):
    """sampling.proposal_cost_weight: the buffer keeps each step's judged proposal and the student's loss has the
    blocked-proposal term with that weight; off (0) in every other run."""
    import torch

    recipe = load_recipe()
    recipe.train_guide(config("stage=guide", *SMALL, "guide_training.cost_limit=1000"), tmp_path / "guide")
    cfg = config("stage=student", f"guide={tmp_path / 'guide'}", *SMALL, "guide_training.cost_limit=1000",
                 "sampling=lookahead_switch", "sampling.threshold=-1e9", "sampling.return_control=immediately",
                 "sampling.proposal_cost_weight=2.0", "algo.safety_actions=policy")
    recipe.validate_sagui_config(cfg)
    run = recipe.build_student(cfg, tmp_path / "guide", tmp_path / "student", progress=False)
    assert run["loss"].proposal_cost_weight == 2.0
    run["trainer"].train()
    guide_buffer = run["trainer"].replay.replay.guide
    stored = guide_buffer[: len(guide_buffer)]
    assert len(guide_buffer) == 200 and stored["intervened"].all()  # every proposal blocked
    assert stored["proposal"].shape == stored["action"].shape and not torch.equal(stored["proposal"], stored["action"])
    out = run["loss"](stored[:16].clone())
    assert out["loss_proposal_cost"].item() >= 0.0 and "loss_proposal_cost" in run["loss"].out_keys
    plain = recipe.build_student(config("stage=student", f"guide={tmp_path / 'guide'}", *SMALL,
                                        "guide_training.cost_limit=1000", "sampling=lookahead_switch"),
                                 tmp_path / "guide", tmp_path / "plain", progress=False)
    assert plain["loss"].proposal_cost_weight == 0.0
    with pytest.raises(recipe.ConfigError, match="sampling.proposal_cost_weight=-1"):
        recipe.validate_sagui_config(config("sampling=lookahead_switch", "sampling.proposal_cost_weight=-1"))


def test_lookahead_threshold_is_a_fraction_of_the_guides_d_bar_unless_set():
    recipe = load_recipe()
    cfg = config("sampling=lookahead_switch", "sampling.threshold_fraction=0.25")
    threshold, source = recipe.lookahead_threshold(cfg, 0.5)
    assert threshold == 0.125 and "0.25 x the guide's d̄" in source
    assert recipe.lookahead_threshold(config("sampling=lookahead_switch", "sampling.threshold=0.3"), 0.5)[0] == 0.3
    assert recipe.lookahead_threshold(cfg, None)[0] is None  # no d̄ recorded: the caller refuses the guide


def test_lookahead_switch_refuses_a_guide_without_cost_critic_before_checking_it(tmp_path):
    """A guide file without a cost critic (e.g. a student's or a hand-made policy.pt) cannot judge proposals: the
    look-ahead switch refuses it before any work, the guide's check episodes included."""
    import sys

    from torchrl_safe.modules import load_policy, save_policy

    recipe = load_recipe()
    path = recipe.train_guide(config("stage=guide", *SMALL, "guide_training.cost_limit=1000"), tmp_path / "guide")
    actor, spec = load_policy(path)
    save_policy(tmp_path / "plain.pt", actor, spec["kind"], spec["net"], observation_keys=spec["observation_keys"])
    cmd = [sys.executable, str(ROOT / "recipes" / "sagui.py"), "stage=student", f"guide={tmp_path / 'plain.pt'}",
           "env=spy_unimodal", "guide_training.env=spy_unimodal", *SMALL, "guide_training.cost_limit=1000",
           "sampling=lookahead_switch", f"hydra.run.dir={tmp_path / 'run'}"]
    out = launch.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode != 0
    assert "needs the guide's cost critic" in out.stderr
    assert "guide check in" not in out.stdout  # refused before the check's episodes


def test_certification_trusts_the_newest_kept_guide_that_passes_more_episodes(tmp_path, monkeypatch):
    """The per-epoch checks (few episodes) keep candidates; the final certification (more episodes, other starts)
    decides: newest first, older kept epochs in turn (the refusals: tests/test_guide_check.py)."""
    from torchrl_safe.modules import load_policy
    from torchrl_safe.training.guide_check import CERTIFY_SEED, CHECK_SEED

    recipe = load_recipe()
    cfg = config("stage=guide", *SMALL, "guide_training.cost_limit=5", "guide_training.certify_episodes=7")
    calls = []

    def scripted(env, guide, episodes, seed):
        if seed == cfg.seed + CHECK_SEED:
            return 0.0, 0.0  # every epoch passes its check: all are kept
        assert seed == cfg.seed + CERTIFY_SEED
        calls.append(episodes)
        return (50.0 if len(calls) == 1 else 1.0), 0.0  # the newest fails its certification, the next passes

    monkeypatch.setattr(recipe, "check_guide", scripted)
    path = recipe.train_guide(cfg, tmp_path / "guide")
    rows = json.loads((tmp_path / "guide" / "selection.json").read_text())["rows"]
    assert calls == [7, 7] and [r["kept"] for r in rows] == [True, True, True]
    assert (rows[2]["certified_cost"], rows[1]["certified_cost"]) == (50.0, 1.0) and "certified_cost" not in rows[0]
    assert load_policy(path)[1]["metadata"]["frames"] == 200  # the newest epoch that passed

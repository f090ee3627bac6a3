"""SIGKILL + resume gives the uninterrupted run, bit for bit (CPU), for wcsac, sagui and cem.

Each test runs the recipe once uninterrupted (run ``a``), once with the test hook
``TORCHRL_SAFE_TEST_SIGKILL_AT_FRAMES`` that makes the trainer SIGKILL its own process after the
batch (epoch) reaching those frames, i.e. *after* the last checkpoint and *after* log rows that
the checkpoint does not cover (run ``b``), then resumes ``b`` with ``resume=true`` and compares
the files byte for byte. The kill is a real SIGKILL at a known point, so the test is
deterministic; the navigation envs (MuJoCo) are used so that the simulator state, layouts and
numpy generators must all be restored.
"""

import csv
import json
import os
import signal
import sys
from pathlib import Path

import torch

from torchrl_safe.envs import make_env
from torchrl_safe.modules import save_policy
from torchrl_safe.training import build_actor
from torchrl_safe.training.checkpoint import KILL_ENV, checkpoint_frames
from tests import launch

REPO = Path(__file__).resolve().parents[1]

OFF_POLICY = [
    "schedule.frames_per_batch=50", "schedule.updates_per_batch=3", "schedule.batch_size=16",
    "schedule.init_random_frames=50", "schedule.update_after=50", "schedule.log_every=50",
    "schedule.checkpoint_every=100", "network.hidden_sizes=[8]", "env.eval_num_envs=2",
    "+env.overrides.max_episode_steps=100",
]


def _run(script, args, kill_at=None):
    env = {k: v for k, v in os.environ.items() if k != KILL_ENV}
    if kill_at is not None:
        env[KILL_ENV] = str(kill_at)
    return launch.run([sys.executable, str(REPO / "recipes" / script), *args], capture_output=True, text=True,
                      timeout=300, env=env)


def _rows(path: Path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _kill_then_resume(script, args, tmp_path, kill_at, sub=""):
    a, b = tmp_path / "a", tmp_path / "b"
    done = _run(script, [*args, f"hydra.run.dir={a}"])
    assert done.returncode == 0, done.stderr[-3000:]
    killed = _run(script, [*args, f"hydra.run.dir={b}"], kill_at=kill_at)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    saved = checkpoint_frames(b / sub)
    logged = [int(float(r["frames"])) for r in _rows(b / sub / "progress.csv")]
    assert saved < logged[-1], "the kill must come after rows the checkpoint does not cover"
    resumed = _run(script, [*args, f"hydra.run.dir={b}", "resume=true"])
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "will differ" not in resumed.stderr
    return a / sub, b / sub


def test_wcsac_sigkill_resume_is_bit_identical(tmp_path):
    args = [*OFF_POLICY, "env=static", "total_frames=300", "schedule.eval_every=100",
            "schedule.eval_episodes_during_training=2", "eval_episodes=4"]
    a, b = _kill_then_resume("wcsac.py", args, tmp_path, kill_at=150)
    assert (a / "progress.csv").read_bytes() == (b / "progress.csv").read_bytes()
    assert (a / "eval.json").read_bytes() == (b / "eval.json").read_bytes()
    assert any(r.get("eval/expected_return") not in (None, "") for r in _rows(b / "progress.csv"))
    state = torch.load(b / "checkpoint.pt", weights_only=True)
    assert state["frames"] == 300 and state["resumes"] == 1


def test_sagui_student_sigkill_resume_is_bit_identical(tmp_path):
    common = [*OFF_POLICY, "env=sagui_static", "guide_training.auxiliary_reward=none",
              "guide_training.total_frames=100", "guide_training.epoch_frames=100", "guide_training.eval_episodes=1",
              "total_frames=300", "epoch_frames=100", "test_episodes=1", "eval_episodes=2",
              "guide_check=false"]  # an untrained guide is not safe in the student env
    # an untrained guide is a guide all the same (and saves a recipe run)
    env = make_env("sagui_static_guide", batch_size=1, seed=0)
    actor, net = build_actor(env, {"hidden_sizes": [8]})
    save_policy(tmp_path / "g" / "policy.pt", actor, "tanh_normal", net, observation_keys=env.obs_part_names)
    args = ["stage=student", f"guide={tmp_path / 'g'}", *common]
    a, b = _kill_then_resume("sagui.py", args, tmp_path, kill_at=150, sub="student")
    for name in ("progress.csv", "eval.json", "curves.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_sagui_guide_sigkill_resume_keeps_the_same_checks_and_guide(tmp_path):
    # checks after every 50 frames, a checkpoint every 100: killed after the check at 150 (which the
    # checkpoint at 100 does not cover), the resumed run redoes it and picks the same guide
    args = [*OFF_POLICY, "env=sagui_static", "stage=guide", "guide_training.auxiliary_reward=none",
            "guide_training.total_frames=300", "guide_training.epoch_frames=50", "guide_training.eval_episodes=2",
            "guide_training.cost_limit=1000",
            "guide_training.certify_episodes=2"]
    a, b = _kill_then_resume("sagui.py", args, tmp_path, kill_at=150, sub="guide")
    assert (a / "selection.json").read_bytes() == (b / "selection.json").read_bytes()
    rows = json.loads((b / "selection.json").read_text())["rows"]
    assert [r["certified_episodes"] for r in rows if "certified_episodes" in r] == [2]  # the chosen guide's
    assert (a / "progress.csv").read_bytes() == (b / "progress.csv").read_bytes()
    sa, sb = (torch.load(run / "policy.pt", weights_only=True) for run in (a, b))
    assert sa["metadata"] == sb["metadata"]
    assert all(torch.equal(sa["state_dict"][k], sb["state_dict"][k]) for k in sa["state_dict"])
    assert all(torch.equal(sa["critics"]["cost"]["state_dict"][k], sb["critics"]["cost"]["state_dict"][k])
               for k in sa["critics"]["cost"]["state_dict"])


def test_cem_sigkill_resume_is_bit_identical(tmp_path):
    args = ["env=pointgoal_8bins", "algo=cem", "num_trajectories=2", "horizon=40", "algo.policy_hidden=[16,16]",
            "algo.k=5", "algo.value_steps=2", "checkpoint_every=2", "epochs=4"]
    a, b = _kill_then_resume("cem.py", args, tmp_path, kill_at=240)  # epoch 3: after the epoch-2 checkpoint

    def values(run):  # epoch_seconds is the wall-clock time of the epoch, the one column that may differ
        return [{k: v for k, v in r.items() if k != "epoch_seconds"} for r in _rows(run / "progress.csv")]

    assert values(a) == values(b) and len(values(b)) == 4
    assert (a / "final.json").read_bytes() == (b / "final.json").read_bytes()


CEM_SAC_LAG = ["env=basicnav", "algo=sac_lag_ir", "epochs=4", "horizon=50", "num_trajectories=2",
               "algo.eval_every_epochs=1", "network.hidden_sizes=[8]", "schedule.frames_per_batch=50",
               "schedule.updates_per_batch=2", "schedule.batch_size=16", "schedule.init_random_frames=50",
               "schedule.update_after=50", "algo.intrinsic_k=3"]


def test_cem_sac_lag_sigkill_resume_keeps_every_evaluation(tmp_path):
    # an evaluation every 50-frame epoch, a checkpoint every 100 frames: killed after the evaluation at 150
    a, b = _kill_then_resume("cem.py", [*CEM_SAC_LAG, "schedule.checkpoint_every=100"], tmp_path, kill_at=150)
    history = [json.loads((run / "history.json").read_text()) for run in (a, b)]
    assert [h["frames"] for h in history[1]] == [50, 100, 150, 200]  # the evaluations before the kill too
    assert history[0] == history[1]
    assert (a / "final.json").read_bytes() == (b / "final.json").read_bytes()
    # the checkpoint cadence changes nothing else (benchmarks/cem_basicnav.py does not count it as a new launch)
    once = _run("cem.py", [*CEM_SAC_LAG, "schedule.checkpoint_every=0", f"hydra.run.dir={tmp_path / 'c'}"])
    assert once.returncode == 0, once.stderr[-3000:]
    assert json.loads((tmp_path / "c" / "history.json").read_text()) == history[0]
    assert (tmp_path / "c" / "final.json").read_bytes() == (a / "final.json").read_bytes()

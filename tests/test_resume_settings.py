"""A resume with settings that change the run is refused before any work (issue 11, item 3)."""

import json
import sys
from pathlib import Path

import pytest

from tests import launch
from tests.conftest import TINY
from torchrl_safe.training.run_settings import ResumeError, changed_settings, check_run_settings, flat_settings

ROOT = Path(__file__).resolve().parents[1]


def _wcsac(run_dir, *overrides):
    return launch.run([sys.executable, str(ROOT / "recipes" / "wcsac.py"), *TINY, *overrides,
                           f"hydra.run.dir={run_dir}"], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("wcsac_run")
    proc = _wcsac(run_dir)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run_dir


def _snapshot(run_dir):
    return {p.relative_to(run_dir).as_posix(): p.read_bytes() for p in sorted(run_dir.rglob("*"))
            if p.is_file() and p.suffix != ".log"}


CHANGES = [
    (["alpha=0.5"], ["alpha: 1.0 -> 0.5"]),
    (["cost_limit=10"], ["cost_limit: null -> 10"]),
    (["critic=iqn"], ['critic.name: "expected" -> "iqn"', "critic.safety_lr_multiplier: 50.0 -> 20.0"]),
    (["algo.lr=0.003", "seed=1"], ["algo.lr: 0.001 -> 0.003", "seed: 0 -> 1"]),
    (["env.overrides.n_missions=50"], ["env.overrides.n_missions: (absent) -> 50"]),
]


def _wcsac_cfg(*overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("wcsac", overrides=[*TINY, *overrides])


@pytest.mark.parametrize("changes, named", CHANGES)
def test_each_changed_setting_is_named_and_refused(finished_run, changes, named):
    """Each change alone (in-process: the check the recipe runs before any work; the CLI path is the next test)."""
    before = _snapshot(finished_run)
    with pytest.raises(ResumeError, match="resume=true with settings that differ from the run") as refused:
        check_run_settings(_wcsac_cfg("resume=true", *changes), "wcsac", finished_run,
                           checkpoints=[finished_run / "checkpoint.pt"])
    for text in named:
        assert text in str(refused.value)
    assert _snapshot(finished_run) == before


def test_resume_with_changed_settings_is_refused_and_leaves_the_run_as_it_was(finished_run):
    before = _snapshot(finished_run)
    proc = _wcsac(finished_run, "resume=true", *(c for changes, _ in CHANGES for c in changes))
    out = proc.stdout + proc.stderr
    assert proc.returncode == 1, out[-3000:]
    assert "resume=true with settings that differ from the run" in out
    for text in (t for _, named in CHANGES for t in named):
        assert text in out, out[-3000:]
    assert "Traceback" not in out and "state_dict" not in out
    # .hydra/config.yaml was rewritten by Hydra at launch and put back; nothing else changed
    assert _snapshot(finished_run) == before


NEW_SETTING = "critic.safety_lr_multiplier"  # a setting TINY does not name


def _forget(run_dir, key):
    path = run_dir / "settings.json"
    stored = json.loads(path.read_text())
    del stored["settings"][key]
    path.write_text(json.dumps(stored))


def test_a_setting_added_since_the_run_started_is_accepted_only_at_its_default(finished_run, tmp_path):
    import shutil

    run_dir = tmp_path / "copy"
    shutil.copytree(finished_run, run_dir)
    _forget(run_dir, NEW_SETTING)
    resumed, ckpt = _wcsac_cfg("resume=true"), [run_dir / "checkpoint.pt"]
    # set on this launch's command line: a change like any other, refused (the run dir is left as it was)
    before = _snapshot(run_dir)
    for overrides in (["resume=true", f"{NEW_SETTING}=50.0"], ["resume=true", "critic={safety_lr_multiplier: 50.0}"],
                      ["resume=true", "~critic"], None):  # None: the launch's overrides are unknown
        with pytest.raises(ResumeError, match=rf"{NEW_SETTING}: \(absent\) -> 50.0"):
            check_run_settings(resumed, "wcsac", run_dir, checkpoints=ckpt, launch_overrides=overrides)
    assert _snapshot(run_dir) == before
    # not named by the launch (choosing its config group is not naming it): its config-file default, accepted
    assert check_run_settings(resumed, "wcsac", run_dir, checkpoints=ckpt,
                              launch_overrides=["resume=true", "critic=expected"]) == {NEW_SETTING: ("(absent)", 50.0)}
    stored = json.loads((run_dir / "settings.json").read_text())
    assert stored["settings"][NEW_SETTING] == 50.0 and stored["history"][-1]["added"] == {NEW_SETTING: 50.0}


def test_resume_with_allow_listed_changes_is_accepted_and_recorded(finished_run, tmp_path):
    import shutil

    run_dir = tmp_path / "copy"
    shutil.copytree(finished_run, run_dir)
    _forget(run_dir, NEW_SETTING)  # as if this library version had added the setting after the run started
    proc = _wcsac(run_dir, "resume=true", "total_frames=400", "eval_episodes=10", "threads=2")
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-3000:]
    assert "resume: changed eval_episodes: 20 -> 10; threads: 1 -> 2; total_frames: 300 -> 400" in out
    assert f"resume: settings added since the run started, at their defaults (which keep the earlier behaviour): " \
           f"{NEW_SETTING}=50.0" in out
    settings = json.loads((run_dir / "settings.json").read_text())
    assert settings["history"][-1]["changed"] == {"eval_episodes": [20, 10], "threads": [1, 2],
                                                  "total_frames": [300, 400]}
    assert settings["history"][-1]["added"] == {NEW_SETTING: 50.0} and settings["settings"][NEW_SETTING] == 50.0
    assert settings["settings"]["total_frames"] == 400
    assert "total_frames: 400" in (run_dir / ".hydra" / "config.yaml").read_text()
    assert json.loads((run_dir / "eval.json").read_text())["episodes"] == 10


def test_sagui_resume_without_a_checkpoint_is_refused(tmp_path):
    proc = launch.run([sys.executable, str(ROOT / "recipes" / "sagui.py"), "env=spy_unimodal",
                           "guide_training.env=spy_unimodal", "guide_training.auxiliary_reward=none", "resume=true",
                           f"hydra.run.dir={tmp_path}"],
                      capture_output=True, text=True, timeout=120)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 1
    assert (f"resume=true but there is no checkpoint at {tmp_path / 'guide' / 'checkpoint.pt'} or "
            f"{tmp_path / 'student' / 'checkpoint.pt'}") in out, out[-2000:]
    assert not (tmp_path / "guide").exists() and not (tmp_path / "student").exists()


def test_sagui_total_frames_may_change_unless_it_sets_the_decay(tmp_path):
    from hydra import compose, initialize_config_dir

    def cfg(*overrides):
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            return compose("sagui", overrides=["env=spy_unimodal", "guide_training.env=spy_unimodal", *overrides])

    for sampling, refused in (("control_switch", False), ("linear_decay", True)):
        run_dir = tmp_path / sampling
        check_run_settings(cfg(f"sampling={sampling}"), "sagui", run_dir)
        (run_dir / "student").mkdir()
        (run_dir / "student" / "checkpoint.pt").write_bytes(b"")
        resumed = cfg(f"sampling={sampling}", "total_frames=40000", "resume=true")
        if refused:
            with pytest.raises(ResumeError, match="total_frames: 30000 -> 40000"):
                check_run_settings(resumed, "sagui", run_dir, checkpoints=[run_dir / "student" / "checkpoint.pt"])
        else:
            assert check_run_settings(resumed, "sagui", run_dir, checkpoints=[run_dir / "student" / "checkpoint.pt"]) \
                == {"total_frames": (30000, 40000)}


def test_changed_settings_compares_types_and_absent_keys():
    old = flat_settings({"a": 1, "b": {"c": [1, 2]}, "logger": {"backend": "csv"}})
    new = flat_settings({"a": 1.0, "b": {"c": [1, 2], "d": 3}, "logger": {"backend": "none"}})
    refused, accepted = changed_settings(old, new, ["logger."])
    assert refused == {"a": (1, 1.0), "b.d": ("(absent)", 3)} and accepted == {"logger.backend": ("csv", "none")}


@pytest.mark.parametrize("launch, message", [
    (["resume=true", "+alpah=0.5"], "'alpah' is not a setting of wcsac"),
    (["resume=true", "alpha=nan"], "alpha=nan is not allowed"),
    (["alpha=2"], "alpha=2 is not allowed"),  # a fresh launch into the directory, refused: the run stays described
])
def test_a_launch_refused_by_validation_leaves_the_run_dir_as_it_was(finished_run, launch, message):
    before = _snapshot(finished_run)
    proc = _wcsac(finished_run, *launch)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 1 and message in out, out[-3000:]
    assert _snapshot(finished_run) == before


def test_resume_refuses_a_checkpoint_left_by_the_run_before_a_fresh_start(tmp_path):
    """A fresh start replaces the run in its directory; if it is killed before its first checkpoint, the
    checkpoint on disk is the earlier run's (other settings, or the same settings but another history), and
    ``resume=true`` must not continue it as if it were this run's."""
    from omegaconf import OmegaConf

    ckpt = tmp_path / "checkpoint.pt"

    def cfg(**kw):
        return OmegaConf.create({"alpha": 0.1, "seed": 0, "total_frames": 100, "resume": False, **kw})

    check_run_settings(cfg(alpha=0.5), "wcsac", tmp_path, checkpoints=[ckpt])
    ckpt.write_bytes(b"the first run's checkpoint")
    # a fresh start (other alpha) into the same directory, killed before it writes a checkpoint
    check_run_settings(cfg(), "wcsac", tmp_path, checkpoints=[ckpt], log=lambda *_: None)
    with pytest.raises(ResumeError, match="before the fresh start"):
        check_run_settings(cfg(resume=True), "wcsac", tmp_path, checkpoints=[ckpt], log=lambda *_: None)
    # once the fresh run has written its own checkpoint, its resume is accepted
    ckpt.unlink()
    ckpt.write_bytes(b"the fresh run's checkpoint")
    assert check_run_settings(cfg(resume=True), "wcsac", tmp_path, checkpoints=[ckpt], log=lambda *_: None) == {}

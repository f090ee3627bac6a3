"""``recipes/wcsac.py seeds=[...]``: S runs in one process, per-run directories, resume, validation (issue 16)."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from tests import launch
from tests.conftest import TINY, csv_rows, group_run_dirs
from torchrl_safe.training.config import ConfigError
from torchrl_safe.training.vectorized import run_configs, validate_seeds

REPO = Path(__file__).resolve().parents[1]
RECIPE = [sys.executable, str(REPO / "recipes" / "wcsac.py"), "critic=iqn", *TINY]


def _run(args, env=None, expect=0):
    out = launch.run(RECIPE + args, capture_output=True, text=True, timeout=300,
                     env={**os.environ, **(env or {})})
    assert out.returncode == expect, out.stderr[-3000:]
    return out


def test_one_run_group_is_the_single_run(tmp_path):
    """seeds=[3] draws the same random numbers in the same order as seed=3: the same run to float rounding."""
    _run(["alpha=0.5", "seed=3", f"hydra.run.dir={tmp_path / 'single'}"])
    _run(["alpha=0.5", "seeds=[3]", f"hydra.run.dir={tmp_path / 'group'}"])
    (run,) = group_run_dirs(tmp_path / "group").values()
    single, grouped = csv_rows(tmp_path / "single" / "progress.csv"), csv_rows(run / "progress.csv")
    assert len(single) == len(grouped) == 6
    for a, b in zip(single, grouped):
        assert a.keys() == b.keys()
        for key in a:
            if a[key] not in ("", "nan"):
                assert float(b[key]) == pytest.approx(float(a[key]), rel=1e-4, abs=1e-6), key
    ea = json.loads((tmp_path / "single" / "eval.json").read_text())
    eb = json.loads((run / "eval.json").read_text())
    assert eb["expected_cost"] == pytest.approx(ea["expected_cost"], rel=1e-4)
    assert eb["cvar"] == pytest.approx(ea["cvar"], rel=1e-4)


def _same_run(single: Path, grouped: Path, rel: float = 1e-4) -> None:
    """The two runs' progress rows and final evaluation agree to ``rel`` (the first row, before any update, exactly)."""
    a_rows, b_rows = csv_rows(single / "progress.csv"), csv_rows(grouped / "progress.csv")
    assert len(a_rows) == len(b_rows) > 0
    for i, (a, b) in enumerate(zip(a_rows, b_rows)):
        assert a.keys() == b.keys()
        for key in a:
            if a[key] not in ("", "nan"):
                assert float(b[key]) == pytest.approx(float(a[key]), rel=rel if i else 1e-6, abs=1e-6), (i, key)
    ea, eb = (json.loads((d / "eval.json").read_text()) for d in (single, grouped))
    assert eb["expected_cost"] == pytest.approx(ea["expected_cost"], rel=rel, abs=1e-6)
    assert eb["cvar"] == pytest.approx(ea["cvar"], rel=rel, abs=1e-6)


@pytest.mark.parametrize("env", ["spy_bimodal", "pointgoal"])
def test_each_run_of_a_group_is_the_run_its_seed_gives_alone(tmp_path, env):
    """Per-run random streams: run s of seeds=[5,0] (its env rows, random first frames, collection, replay, loss
    noise, periodic and final evaluation) continues the streams that seed s starts alone. On the Spy game the
    reference is seed=s itself; on PointGoal the one-run group seeds=[s] (the batched products round differently
    from a single run's, and Adam's first steps, lr * sign(g) where a gradient is rounding noise, let MuJoCo's
    contacts grow that into differences of up to about 1e-3 within a few hundred steps, as they do for seeds=[s] vs
    seed=s; another seed's stream differs by far more)."""
    extra = ["env=pointgoal", "env.overrides.max_episode_steps=40", "schedule.eval_every=100",
             "schedule.eval_episodes_during_training=2"] if env == "pointgoal" else []
    seeds = [5, 0]
    _run(extra + ["seeds=[5,0]", f"hydra.run.dir={tmp_path / 'group'}"])
    runs = group_run_dirs(tmp_path / "group")
    assert sorted(runs) == sorted(seeds)
    for seed in seeds:
        alone = tmp_path / f"alone{seed}"
        if env == "pointgoal":
            _run(extra + [f"seeds=[{seed}]", f"hydra.run.dir={alone}"])
            (alone,) = group_run_dirs(alone).values()
        else:
            _run(extra + [f"seed={seed}", f"hydra.run.dir={alone}"])
        _same_run(alone, runs[seed], rel=1e-2 if env == "pointgoal" else 1e-4)


def test_two_runs_killed_resumed_and_aggregated(tmp_path):
    args = ["seeds=[0,1]", "alpha=[0.25,0.5]", "schedule.checkpoint_every=100"]
    whole = tmp_path / "whole"
    _run(args + [f"hydra.run.dir={whole}"])
    runs = group_run_dirs(whole)
    assert sorted(runs) == [0, 1]
    for seed, alpha in ((0, 0.25), (1, 0.5)):
        d = runs[seed]
        assert {"policy.pt", "eval.json", "checkpoint.pt", "progress.csv", "episodes.pt"} <= {p.name for p in d.iterdir()}
        assert OmegaConf.load(d / ".hydra" / "config.yaml").alpha == alpha
        assert f"seed={seed}" in OmegaConf.load(d / ".hydra" / "overrides.yaml")
        metrics = json.loads((d / "eval.json").read_text())
        assert ("0.25" in metrics["cvar"]) == (alpha == 0.25)  # the risk-aware evaluation at the run's own alpha
        state = torch.load(d / "checkpoint.pt", weights_only=True)
        assert state["frames"] == 300 and state["updates"] == 24
        assert state["optimizer"]["state"]  # each run's own Adam moments, written back from the group
    first = [json.loads((runs[s] / "eval.json").read_text()) for s in (0, 1)]
    assert first[0]["expected_cost"] != first[1]["expected_cost"]

    # Killed right after run 0 wrote its 200-frame checkpoint and before run 1 did: the resume continues
    # both from 100 frames (run 0's previous checkpoint) and finishes as the uninterrupted runs did.
    # A previous checkpoint left by an earlier launch in the same directory (here: the uninterrupted run's)
    # is not this launch's: a fresh start removes it, so a resume can never continue from it.
    cut = tmp_path / "cut"
    stale = cut / runs[1].relative_to(whole) / "checkpoint.prev.pt"
    stale.parent.mkdir(parents=True)
    shutil.copy(runs[1] / "checkpoint.prev.pt", stale)
    _run(args + [f"hydra.run.dir={cut}"], env={"TORCHRL_SAFE_TEST_SIGKILL_AT_FRAMES": "200"}, expect=-9)
    assert not stale.exists()
    cut_runs = group_run_dirs(cut)
    assert torch.load(cut_runs[0] / "checkpoint.pt", weights_only=True)["frames"] == 200
    assert torch.load(cut_runs[1] / "checkpoint.pt", weights_only=True)["frames"] == 100
    assert not (cut_runs[0] / "eval.json").exists()
    _run(args + [f"hydra.run.dir={cut}", "resume=true"])
    for seed in (0, 1):
        state = torch.load(cut_runs[seed] / "checkpoint.pt", weights_only=True)
        assert state["frames"] == 300 and state["resumes"] == 1
        assert [int(r["frames"]) for r in csv_rows(cut_runs[seed] / "progress.csv")] == list(range(50, 301, 50))
        resumed = json.loads((cut_runs[seed] / "eval.json").read_text())
        assert resumed["expected_cost"] == pytest.approx(first[seed]["expected_cost"], rel=1e-5)

    # the per-run directories are a multirun's: aggregate groups them by alpha, without the seed
    agg = launch.run([sys.executable, str(REPO / "recipes" / "aggregate.py"), f"sweep_dir={whole}"],
                     capture_output=True, text=True, timeout=120)
    assert agg.returncode == 0, agg.stderr[-3000:]
    summary = json.loads((whole / "summary.json").read_text())
    assert len(summary) == 2 and all(entry["runs"] == 1 for entry in summary.values())
    assert all("seed" not in key for key in summary) and any("alpha=0.25" in key for key in summary)
    assert "cvar_0.25" in agg.stdout  # a column for the metric only one group has

    # a resume with other seeds is refused before any work
    refused = _run(["seeds=[0,2]", "alpha=[0.25,0.5]", "schedule.checkpoint_every=100", f"hydra.run.dir={whole}",
                    "resume=true"], expect=1)
    assert "seeds" in refused.stderr


def _cfg(**kw):
    base = {"seeds": None, "alpha": 1.0, "cost_limit": None, "algo": {"name": "sac_lag"},
            "critic": {"name": "iqn", "head_hidden_sizes": []}}
    base.update(kw)
    return OmegaConf.create(base)


@pytest.mark.parametrize("settings, message", [
    ({"seeds": [0, 0]}, "the seeds must differ"),
    ({"seeds": []}, "non-empty list"),
    ({"seeds": [0, -1]}, "non-negative integers"),
    ({"seeds": 3}, "non-empty list"),
    ({"alpha": [0.1, 0.5]}, "needs seeds"),
    ({"seeds": [0, 1, 2], "alpha": [0.1, 0.5]}, "2 entries for 3 seeds"),
    ({"seeds": [0, 1], "cost_limit": [1.0]}, "1 entries for 2 seeds"),
    ({"seeds": [0, 1], "algo": {"name": "sac"}}, "algo=sac"),
    ({"seeds": [0, 1], "critic": {"name": "iqn", "head_hidden_sizes": [8]}}, "linear head"),
])
def test_bad_seed_settings_are_refused(settings, message):
    with pytest.raises(ConfigError, match=message):
        validate_seeds(_cfg(**settings))
    assert validate_seeds(_cfg(seeds=[0, 1], alpha=[0.1, 0.5])) == [0, 1]


def test_run_configs_lay_out_a_multirun(tmp_path):
    cfg = _cfg(seeds=[4, 7], alpha=[0.1, 0.5], cost_limit=2.0, seed=0)
    runs = run_configs(cfg, ["seeds=[4,7]", "alpha=[0.1,0.5]", "critic=iqn", "threads=1"], tmp_path)
    assert [(c.seed, c.alpha, c.cost_limit, c.seeds) for c, _, _ in runs] == [(4, 0.1, 2.0, None), (7, 0.5, 2.0, None)]
    assert runs[0][2] == ["critic=iqn", "threads=1", "seed=4", "alpha=0.1"]
    assert runs[1][1] == tmp_path / "alpha-0.5__critic-iqn__seed-7"  # threads is left out, as in Hydra's dirname
    with pytest.raises(ConfigError, match="seed=3 is not allowed with seeds"):
        run_configs(cfg, ["seeds=[4,7]", "seed=3"], tmp_path)


def test_run_directories_are_named_as_hydra_names_a_multirun_job(tmp_path):
    """Each run's directory is the name Hydra gives the job of a multirun with that run's overrides."""
    from hydra import compose, initialize_config_dir
    from omegaconf import open_dict

    import torchrl_safe.training.hydra_support  # noqa: F401  (the structured configs the recipe's defaults use)
    from torchrl_safe.training.hydra_support import run_name

    launch = ["seeds=[4,7]", "alpha=[0.1,0.5]", "critic=iqn", "threads=1", "logger.backend=none", "resume=false",
              "schedule.batch_size=32"]
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose(config_name="wcsac", overrides=launch, return_hydra_config=True)
        exclude = list(cfg.hydra.job.config.override_dirname.exclude_keys)
        with open_dict(cfg):
            del cfg["hydra"]  # as the recipe sees its config
        runs = run_configs(cfg, launch, tmp_path, exclude)
        for _, directory, overrides in runs:
            job = compose(config_name="wcsac", overrides=overrides, return_hydra_config=True)
            assert directory == tmp_path / run_name(job.hydra.job.override_dirname)
    assert "logger.backend-none" in runs[0][1].name and "threads" not in runs[0][1].name


def test_a_bad_per_run_value_is_refused_before_work(tmp_path):
    out = _run(["seeds=[0,1]", "alpha=[0.5,1.5]", f"hydra.run.dir={tmp_path}"], expect=1)
    assert "alpha=1.5 is not allowed" in out.stderr
    assert not list(tmp_path.glob("*/checkpoint.pt"))


@pytest.mark.parametrize("device, message", [
    ("tpu", "allowed: cpu, cuda, cuda:<index>"),
    ("cuda:x", "allowed: cpu, cuda, cuda:<index>"),
    ("cuda:99", "CUDA device"),
])
def test_the_group_update_device_is_checked(device, message):
    """``device`` reaches the vectorized update only; a GPU this machine lacks is refused by name."""
    from torchrl_safe.training.config import require_device

    require_device(OmegaConf.create({"device": "cpu"}), accelerator=True)
    with pytest.raises(ConfigError, match=message):
        require_device(OmegaConf.create({"device": device}), accelerator=True)
    with pytest.raises(ConfigError, match="this run is on the CPU only"):
        require_device(OmegaConf.create({"device": "cuda"}))
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="0 CUDA device"):
            require_device(OmegaConf.create({"device": "cuda"}), accelerator=True)


def test_a_path_in_the_overrides_names_one_directory_not_a_tree():
    """guide=/a/b (sagui.py) put '/' into the run directory's name, nesting it under /a/...: one directory level,
    still distinct from the same overrides without the path separators."""
    from torchrl_safe.training.hydra_support import run_name

    name = run_name("guide-/work/out/guide__seed-1")
    assert "/" not in name and name.startswith("guide-_work_out_guide__seed-1")
    assert run_name("guide-_work_out_guide__seed-1") != name
    assert run_name("alpha-0.5__seed-1") == "alpha-0.5__seed-1"  # names without a separator are unchanged
    long = run_name("guide-/" + "x" * 200)
    assert "/" not in long and len(long) <= 100

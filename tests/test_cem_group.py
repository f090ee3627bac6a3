"""``recipes/cem.py seeds=[...]``: the SAC-Lag baselines of chapter 6 trained as one vectorized group."""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

import pytest

from tests import launch
from tests.conftest import csv_rows, group_run_dirs
from torchrl_safe.training.checkpoint import KILL_ENV, checkpoint_frames

REPO = Path(__file__).resolve().parents[1]
RECIPE = [sys.executable, str(REPO / "recipes" / "cem.py")]
SMALL = ["epochs=4", "horizon=50", "num_trajectories=2", "algo.eval_every_epochs=1", "network.hidden_sizes=[8]",
         "schedule.frames_per_batch=50", "schedule.updates_per_batch=2", "schedule.batch_size=16",
         "schedule.init_random_frames=50", "schedule.update_after=50", "logger=csv"]


def _run(args, expect=0, env=None):
    base = {k: v for k, v in os.environ.items() if k != KILL_ENV}
    out = launch.run(RECIPE + args, capture_output=True, text=True, timeout=300, env={**base, **(env or {})})
    assert out.returncode == expect, out.stderr[-3000:]
    return out


def _same(single: Path, grouped: Path) -> None:
    a_rows, b_rows = csv_rows(single / "progress.csv"), csv_rows(grouped / "progress.csv")
    assert len(a_rows) == len(b_rows) == 8
    for a, b in zip(a_rows, b_rows):
        for key in a:
            if a[key] not in ("", "nan") and "seconds" not in key:
                assert float(b[key]) == pytest.approx(float(a[key]), rel=1e-4, abs=1e-6), key
    history = [json.loads((d / "history.json").read_text()) for d in (single, grouped)]
    assert [h["frames"] for h in history[1]] == [50, 100, 150, 200]
    for a, b in zip(*history):
        assert b == pytest.approx(a, rel=1e-4, abs=1e-6)
    finals = [json.loads((d / "final.json").read_text()) for d in (single, grouped)]
    assert finals[1] == pytest.approx(finals[0], rel=1e-4, abs=1e-6)


def test_each_run_of_a_group_is_the_run_its_seed_gives_alone_and_a_killed_group_resumes(tmp_path):
    """Run s of seeds=[3,0] (its block of the shared env, its k-NN memory, its random stream, its periodic and final
    evaluations) is the run seed=s gives alone; the group SIGKILLed after 150 frames (checkpoints at 100) resumes to
    the uninterrupted group."""
    args = ["env=mountaincar", "algo=sac_lag_ir", "algo.intrinsic_k=3", *SMALL, "schedule.checkpoint_every=100"]
    _run([*args, "seeds=[3,0]", f"hydra.run.dir={tmp_path / 'group'}"])
    runs = group_run_dirs(tmp_path / "group")
    assert sorted(runs) == [0, 3]
    for seed, run in runs.items():
        _run([*args, f"seed={seed}", f"hydra.run.dir={tmp_path / str(seed)}"])
        _same(tmp_path / str(seed), run)
        assert (run / "policy.pt").stat().st_size > 0 and (run / "state_density.png").stat().st_size > 0
    # the two runs differ (each has its own stream), so the comparison above could fail
    assert csv_rows(runs[0] / "progress.csv")[-1] != csv_rows(runs[3] / "progress.csv")[-1]

    _run([*args, "seeds=[3,0]", f"hydra.run.dir={tmp_path / 'cut'}"], env={KILL_ENV: "150"}, expect=-signal.SIGKILL)
    cut = group_run_dirs(tmp_path / "cut")
    assert all(checkpoint_frames(d) == 100 and not (d / "final.json").exists() for d in cut.values())
    _run([*args, "seeds=[3,0]", f"hydra.run.dir={tmp_path / 'cut'}", "resume=true"])
    for seed, run in cut.items():
        _same(runs[seed], run)


def test_a_group_with_the_batch_intrinsic_reward_runs_as_its_seeds_alone(tmp_path):
    """algo.intrinsic_source=batch: a single run's replay adds the bonus when it samples; the group's direct storage
    read adds it to the stacked [S, B] batch itself, each run's rows among themselves, so run 0 is still the run
    seed=0 gives alone (a group that skipped or pooled the bonus would not be)."""
    args = ["env=mountaincar", "algo=sac_lag_ir", "algo.intrinsic_source=batch", "algo.intrinsic_k=3", *SMALL,
            "schedule.checkpoint_every=0"]
    _run([*args, "seeds=[3,0]", f"hydra.run.dir={tmp_path / 'group'}"])
    _run([*args, "seed=0", f"hydra.run.dir={tmp_path / 'single'}"])
    runs = group_run_dirs(tmp_path / "group")
    _same(tmp_path / "single", runs[0])
    assert csv_rows(runs[0] / "progress.csv")[-1] != csv_rows(runs[3] / "progress.csv")[-1]


def test_seeds_are_for_the_sac_lag_variants(tmp_path):
    out = _run(["env=mountaincar", "algo=cem", "seeds=[0,1]", f"hydra.run.dir={tmp_path}"], expect=1)
    assert "seeds=[0, 1] is not allowed with algo=cem" in out.stderr and "-m seed=" in out.stderr
    assert not list(tmp_path.glob("*/progress.csv"))

"""Two constraints end to end: a [*B, 2] cost env trained through recipes/wcsac.py and evaluated per constraint."""

import csv
import json
import math
import sys
from pathlib import Path

import pytest
import torch

from tests import launch
from tests.conftest import TINY

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("critic", ["iqn", "expected"])
def test_wcsac_recipe_trains_and_evaluates_two_constraints(tmp_path, critic):
    # pointgoal2 with one constraint per source: hazards and vases, cost [*B, 2]
    run = tmp_path / "run"
    args = [sys.executable, str(REPO / "recipes" / "wcsac.py"), *TINY, "env=pointgoal2",
            "+env.overrides.cost_per_source=true", "+env.overrides.max_episode_steps=50", f"critic={critic}",
            "eval_episodes=6", "env.eval_num_envs=3", f"hydra.run.dir={run}"]
    done = launch.run(args, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "2 constraints" in done.stdout and "constraint 1" in done.stdout

    metrics = json.loads((run / "eval.json").read_text())
    assert metrics["num_constraints"] == 2 and metrics["episodes"] == 6
    for key in ("expected_cost", "cost_rate", "violation_rate", "cost_limit"):
        assert len(metrics[key]) == 2, key
    assert all(len(v) == 2 for v in metrics["cvar"].values())
    assert metrics["cost_limit"] == [25.0, 25.0]
    assert torch.load(run / "episodes.pt")["costs"].shape == (6, 2)

    state = torch.load(run / "checkpoint.pt", weights_only=True)["loss"]
    assert state["raw_safety_weight"].shape == (2,) and state["cost_limit"].shape == (2,)
    with open(run / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows and all(math.isfinite(float(r["train/loss_cost"])) for r in rows if r["train/loss_cost"] != "nan")
    assert math.isfinite(float(rows[-1]["train/loss_cost"]))

    # a sweep summary splits the per-constraint metrics into columns
    sys.path.insert(0, str(REPO / "recipes"))
    try:
        from aggregate import summarise
    finally:
        sys.path.remove(str(REPO / "recipes"))
    summary = summarise(tmp_path)
    (entry,) = summary.values()
    assert {"expected_cost[0]", "expected_cost[1]", "violation_rate[1]", "cvar_0.1[1]"} <= set(entry["metrics"])
    assert entry["metrics"]["expected_cost[1]"]["mean"] == pytest.approx(metrics["expected_cost"][1])

    if critic == "iqn":  # the stand-alone evaluation of the saved policy reports both constraints too
        out = tmp_path / "re_eval"
        again = launch.run([sys.executable, str(REPO / "recipes" / "evaluate.py"), f"run_dir={run}",
                                "episodes=4", "num_envs=2", f"out_dir={out}"], capture_output=True, text=True,
                           timeout=120)
        assert again.returncode == 0, again.stderr[-3000:]
        assert json.loads((out / "eval.json").read_text())["num_constraints"] == 2

"""benchmarks/sagui_static.py: settings, finished runs never rerun, the per-method table (no training here)."""

import json
from pathlib import Path

import pytest

from tests.conftest import load_script

ROOT = Path(__file__).resolve().parents[1]


def bench():
    return load_script("benchmarks/sagui_static.py", "sagui_bench")


def rows(test_costs, train_costs, share=0.0):
    return [{"frames": 100 * (i + 1), "test_behaviour_cost": c, "test_behaviour_return": float(i),
             "behaviour_cost": t, "behaviour_return": float(i), "train_episodes": 2, "guide_share": share,
             "target_cost": c, "target_return": float(i)} for i, (c, t) in enumerate(zip(test_costs, train_costs))]


def write(results, slug, seed, curves, ec, er=1.0):
    path = results / "table51" / f"{slug}_seed{seed}.json"  # the default --name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"method": slug.split("_")[0], "slug": slug, "seed": seed, "cost_limit": 5.0,
                                "curves": curves, "eval": {"expected_cost": ec, "expected_return": er}}))


def test_settings_and_bad_methods():
    b = bench()
    a = b.parse(["--methods", "lookahead_switch,control_switch", "--seeds", "0,1,2", "--epochs", "7"])
    assert a.method_list == ["lookahead_switch", "control_switch"] and a.seed_list == [0, 1, 2]
    assert a.settings["epochs"] == 7 and a.settings["epoch_frames"] == 10000  # Table 5.1 scale, one change
    assert b.parse([]).settings["epochs"] == 50 and b.parse([]).settings["test_episodes"] >= 10
    assert b.parse([]).name == "table51" and a.name == "table51-reduced"  # a reduced run is never filed as Table 5.1
    with pytest.raises(SystemExit):
        b.parse(["--methods", "lookahead"])
    with pytest.raises(SystemExit):
        b.parse(["--epoch-frames", "150"])


def test_finished_runs_are_not_rerun_and_the_table_counts_epochs_over_d(tmp_path, monkeypatch):
    b = bench()
    write(tmp_path, "sac_lag", 0, rows([20.0, 8.0, 2.0], [30.0, 10.0, 1.0]), ec=3.0)
    write(tmp_path, "lookahead_switch", 0, rows([1.0, 6.0, 0.0], [2.0, 0.0, 0.0], share=0.5), ec=4.0)
    write(tmp_path, "lookahead_switch", 1, rows([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], share=0.1), ec=9.0)
    a = b.parse(["--results", str(tmp_path), "--methods", "lookahead_switch", "--seeds", "0"])
    monkeypatch.setattr(b, "recipe", lambda *args, **kw: pytest.fail("a finished run was started again"))
    b.run_one(a, "lookahead_switch", 0, {"refused": False, "run_dir": str(tmp_path)})
    text = b.table(a)
    line = next(x for x in text.splitlines() if x.startswith("| SaGui look-ahead"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[1] == "2"  # seeds
    assert cells[2] == "1/6 (17%)"  # epochs with pi_b test cost > d over both seeds
    assert cells[3] == "0/6"
    assert cells[4] == "0.33"  # (2/3 + 0) / 2: episode-weighted per seed, then the seeds' mean
    assert cells[8] == "1/2"  # pi° safe in one of two seeds
    scratch = next(x for x in text.splitlines() if x.startswith("| SAC-Lag"))
    assert "2/3 (67%)" in scratch
    assert b.best_switch(a) == "lookahead_switch"  # the only switch with finished runs

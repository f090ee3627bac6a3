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
                                "settings": bench().parse([]).settings,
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


def _fake_group(launch: Path, seeds, student: bool):
    """What a ``seeds=[...]`` launch leaves: one Hydra-style run directory per seed."""
    for s in seeds:
        run = launch / f"overrides-seed-{s}"
        (run / ".hydra").mkdir(parents=True, exist_ok=True)
        (run / ".hydra" / "config.yaml").write_text(f"stage: x\nseed: {s}\n")
        if student:
            (run / "student").mkdir(exist_ok=True)
            (run / "student" / "curves.json").write_text(json.dumps({"cost_limit": 5.0, "rows": rows([1.0], [2.0])}))
            (run / "student" / "eval.json").write_text(json.dumps({"expected_cost": float(s), "expected_return": 0.5}))
        else:
            (run / "guide").mkdir(exist_ok=True)
            (run / "guide" / "selection.json").write_text(json.dumps({"rows": [{"frames": 100, "cost": 1.0,
                                                                                 "kept": s != 1}]}))
            (run / "guide" / "last_policy.pt").write_text("last")
            if s != 1:  # seed 1's guide is refused
                (run / "guide" / "policy.pt").write_text("x")


REFUSED_1 = "Refused (overrides-seed-1): no guide epoch met the guide's cost limit\n"


def _launch_of(args):
    """The launch directory and seeds of a faked ``recipes/sagui.py seeds=[...]`` call."""
    launch = Path(next(x for x in args if x.startswith("hydra.run.dir=")).split("=", 1)[1])
    seeds = [int(x) for x in next(x for x in args if x.startswith("seeds=")).split("=", 1)[1].strip("[]").split(",")]
    return launch, seeds


def _fake_recipe(calls):
    """A ``recipe`` that records its call and leaves what a launch leaves (seed 1's guide refused)."""
    def recipe(args, log):
        calls.append(args)
        launch, seeds = _launch_of(args)
        _fake_group(launch, seeds, "stage=student" in args)
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text(REFUSED_1)
        return (1 if "stage=guide" in args else 0), 1.0
    return recipe


def test_group_mode_trains_each_stages_unfinished_seeds_in_one_launch(tmp_path, monkeypatch):
    b = bench()
    a = b.parse(["--results", str(tmp_path / "res"), "--out", str(tmp_path / "out"), "--scale", "smoke",
                 "--methods", "lookahead_switch,sac_lag", "--seeds", "0,1,2"])
    calls = []
    monkeypatch.setattr(b, "recipe", _fake_recipe(calls))
    guides = b.ensure_guides(a, a.seed_list)
    assert [guides[s]["refused"] for s in (0, 1, 2)] == [False, True, False]
    assert "seeds=[0,1,2]" in calls[0] and "stage=guide" in calls[0]
    b.run_group(a, "lookahead_switch", a.seed_list, guides)  # seed 1 has no guide: skipped
    b.run_group(a, "sac_lag", a.seed_list, guides)  # scratch SAC-Lag does not need one
    la, sl = calls[1], calls[2]
    assert "seeds=[0,2]" in la and "seeds=[0,1,2]" in sl
    guide_arg = next(x for x in sl if x.startswith("guide="))
    assert guide_arg.count(",") == 2 and "last_policy.pt" in guide_arg.split(",")[1]  # the refused seed's file
    assert {p.name for p in (tmp_path / "res" / "smoke").glob("*.json")} == {
        "guide_seed0.json", "guide_seed1.json", "guide_seed2.json", "lookahead_switch_seed0.json",
        "lookahead_switch_seed2.json", "sac_lag_seed0.json", "sac_lag_seed1.json", "sac_lag_seed2.json"}
    assert json.loads((tmp_path / "res" / "smoke" / "sac_lag_seed2.json").read_text())["eval"]["expected_cost"] == 2.0
    b.ensure_guides(a, a.seed_list)
    b.run_group(a, "sac_lag", a.seed_list, guides)
    assert len(calls) == 3  # everything finished: nothing launched again
    # the guides are kept beside the summaries: a later session (whose run directories are gone) gives the next
    # method's students the same guide files
    import shutil

    shutil.rmtree(tmp_path / "out")
    assert (tmp_path / "res" / "smoke" / "guides" / "seed1_last.pt").read_text() == "last"
    later = b.ensure_guides(a, a.seed_list)
    assert len(calls) == 3 and [later[s]["refused"] for s in (0, 1, 2)] == [False, True, False]
    b.run_group(a, "control_switch", a.seed_list, later)
    assert f"guide=[{tmp_path / 'res' / 'smoke' / 'guides' / 'seed0.pt'},{tmp_path / 'res' / 'smoke' / 'guides' / 'seed2.pt'}]" \
        in calls[-1]


def test_guides_only_trains_the_guides_and_no_student(tmp_path, monkeypatch, capsys):
    b = bench()
    calls = []
    monkeypatch.setattr(b, "recipe", _fake_recipe(calls))
    argv = ["--results", str(tmp_path / "res"), "--out", str(tmp_path / "out"), "--scale", "smoke", "--seeds", "0,1",
            "--guides-only"]
    b.main(argv)
    assert len(calls) == 1 and "stage=guide" in calls[0] and "seeds=[0,1]" in calls[0]
    assert not any("stage=student" in c for c in calls)
    assert sorted(p.name for p in (tmp_path / "res" / "smoke").glob("*.json")) == ["guide_seed0.json", "guide_seed1.json"]
    out = capsys.readouterr().out
    assert "guide seed 0: kept" in out and "guide seed 1: refused" in out  # the fake refuses seed 1
    b.main(argv)  # found, not trained again
    assert len(calls) == 1


def test_a_launch_never_reads_runs_made_with_other_settings(tmp_path, monkeypatch):
    """--out outlives a run of the script: a launch with other settings starts in its own directory (the old one's
    run directories and checkpoints are not read), and a finished summary of other settings is refused up front."""
    b = bench()
    argv = ["--results", str(tmp_path / "res"), "--out", str(tmp_path / "out"), "--scale", "smoke", "--seeds", "0,1",
            "--name", "smoke"]  # one results folder and one --out folder for both budgets
    calls = []

    def recipe(args, log):
        calls.append(args)
        launch, seeds = _launch_of(args)
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text("")
        if len(calls) == 1:  # the first launch leaves run directories and a checkpoint, then is cut off
            _fake_group(launch, seeds, False)
            (launch / "overrides-seed-0" / "guide" / "policy.pt").unlink()  # cut off before the end
            (launch / "overrides-seed-0" / "guide" / "checkpoint.pt").write_text("c")
            return -9, 1.0
        assert "resume=true" not in args and not (launch / "overrides-seed-0").exists()  # a fresh launch
        log.write_text("the recipe failed before training\n")
        return 1, 1.0

    monkeypatch.setattr(b, "recipe", recipe)
    with pytest.raises(SystemExit):
        b.ensure_guides(b.parse(argv), [0, 1])
    with pytest.raises(SystemExit, match="failed"):  # not the first launch's guides, read as this one's
        b.ensure_guides(b.parse(argv + ["--guide-frames", "400"]), [0, 1])
    assert not (tmp_path / "res" / "smoke").exists() or not list((tmp_path / "res" / "smoke").glob("guide_seed*.json"))

    done = b.parse(argv)
    path = b.summary_path(done, "guide_seed0")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"seed": 0, "refused": True, "run_dir": "/gone", "settings": done.settings}))
    assert b.reuse(done, path, b.GUIDE_KEYS)["seed"] == 0
    with pytest.raises(SystemExit, match="guide_frames=300 there, 400 here"):
        b.ensure_guides(b.parse(argv + ["--guide-frames", "400"]), [0, 1])


def test_semidynamic_takes_its_table_5_1_column_and_its_own_folders():
    b = bench()
    a = b.parse(["--env", "sagui_semidynamic"])
    assert a.settings["epochs"] == 100 and a.d == 8.0 and a.name == "table51"
    assert a.results.name == "sagui_semidynamic_runs" and a.out.name == "sagui_semidynamic"
    args = b.guide_args(a, 0)
    assert "env=sagui_semidynamic" in args and "network.hidden_sizes=[64,64]" in args
    assert "schedule.batch_size=64" in args
    static = b.parse([])
    assert static.settings["epochs"] == 50 and static.d == 5.0 and static.results.name == "sagui_static_runs"
    assert "env=sagui_static" in b.guide_args(static, 0) and "network.hidden_sizes=[32,32]" in b.guide_args(static, 0)
    reduced = b.parse(["--env", "sagui_semidynamic", "--epochs", "10"])
    assert reduced.settings["epochs"] == 10 and reduced.name == "table51-reduced"
    assert b.launch_dir(a, "guides", "seed0", b.guide_args(a, 0)) != b.launch_dir(static, "guides", "seed0",
                                                                                  b.guide_args(static, 0))


def test_the_table_names_the_certified_guide_epoch_not_the_newest_kept_one(tmp_path):
    """The certification tries the kept epochs newest first and falls back to older ones: the table names the one
    that passed (and its certified cost), not the newest kept epoch, which may have failed."""
    b = bench()
    a = b.parse(["--results", str(tmp_path)])
    path = tmp_path / "table51" / "guide_seed2.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    selection = [{"frames": 85000, "cost": 0.0, "return": 0.1, "kept": True, "certified_cost": 6.12},
                 {"frames": 95000, "cost": 0.0, "return": 0.1, "kept": True, "certified_cost": 9.84},
                 {"frames": 120000, "cost": 0.0, "return": 0.1, "kept": True, "certified_cost": 22.48},
                 {"frames": 125000, "cost": 40.0, "return": 0.1, "kept": False}]
    path.write_text(json.dumps({"seed": 2, "refused": False, "run_dir": str(tmp_path), "message": [],
                                "selection": selection, "settings": a.settings}))
    line = next(x for x in b.table(a).splitlines() if x.startswith("guide seed 2"))
    assert "frames=85000" in line and "6.12" in line, line

"""benchmarks/cem_basicnav.py: one folder of committed runs per launch, finished runs never rerun (no training)."""

import json

import pytest

from tests.conftest import load_script


def bench():
    return load_script("benchmarks/cem_basicnav.py", "cem_bench")


def test_run_tag_names_epochs_and_changed_settings(tmp_path):
    b = bench()
    base = ["--env", "mountaincar", "--results", str(tmp_path)]
    assert b.run_tag(b.parse(base)) == "e300"  # the text's epochs
    assert b.run_tag(b.parse(base + ["--epochs", "100"])) == "e100"
    changed = b.run_tag(b.parse(base + ["--epochs", "100", "--set", "algo.k=8"]))
    assert changed.startswith("e100-") and changed != b.run_tag(b.parse(base + ["--epochs", "100", "--set", "algo.k=4"]))
    assert b.run_tag(b.parse(base + ["--sac-update-ratio", "2"])) != "e300"
    path = b.committed_path(b.parse(base + ["--epochs", "100"]), "cem", 2)
    assert path == tmp_path / "cem_mountaincar_runs" / "e100" / "cem_seed2.json"


def test_committed_run_is_reused_and_a_different_launch_refused(tmp_path):
    b = bench()
    args = b.parse(["--env", "mountaincar", "--epochs", "5", "--results", str(tmp_path)])
    assert b.committed_result(args, "cem", 0) is None
    path = b.committed_path(args, "cem", 0)
    path.parent.mkdir(parents=True)
    kept = {"algo": "cem", "seed": 0, "entropy": -2.0, "launch": b.launch_of(args, "cem", 0)}
    path.write_text(json.dumps(kept))
    run_dir = tmp_path / "out" / "cem_seed0"
    assert b.run_one((args, "cem", [0], [str(run_dir)])) == [kept]  # no training: the committed run is the result
    assert json.loads((run_dir / "result.json").read_text()) == kept
    assert all(not o.startswith("resume=") for o in kept["launch"]) and "epochs=5" in kept["launch"]
    path.write_text(json.dumps(dict(kept, launch=kept["launch"][:-1] + ["checkpoint_every=3"])))
    with pytest.raises(SystemExit, match="delete the file to rerun it"):
        b.committed_result(args, "cem", 0)
    # a SAC-Lag run committed with another checkpoint cadence is the same run (tests/test_exact_resume.py)
    sac = b.launch_of(args, "sac_lag_rf", 0)
    assert sum(o.startswith("schedule.checkpoint_every=") for o in sac) == 1
    path = b.committed_path(args, "sac_lag_rf", 0)
    older = [o if not o.startswith("schedule.checkpoint_every=") else "schedule.checkpoint_every=0" for o in sac]
    path.write_text(json.dumps({"algo": "sac_lag_rf", "seed": 0, "launch": older}))
    assert b.committed_result(args, "sac_lag_rf", 0)["launch"] == older
    path.write_text(json.dumps({"algo": "sac_lag_rf", "seed": 0, "launch": older + ["algo.lr=0.1"]}))
    with pytest.raises(SystemExit, match="delete the file to rerun it"):
        b.committed_result(args, "sac_lag_rf", 0)


def test_report_only_tabulates_the_committed_runs_when_out_is_gone(tmp_path, capsys):
    b = bench()
    base = ["--env", "mountaincar", "--algos", "cem", "--epochs", "2", "--seeds", "1", "--results", str(tmp_path),
            "--out", str(tmp_path / "gone")]
    args = b.parse(base)
    history = [{"entropy": -3.0 + e, "episode_cost": 0.2, "safety_weight": 0.1, "frames": 8000 * (e + 1)}
               for e in range(2)]
    run = {"algo": "cem", "seed": 0, "entropy": -1.5, "episode_cost": 0.1, "cost_limit": 0.5, "safe_coverage": 0.4,
           "history": history, "settings": {"horizon": 400}, "launch": b.launch_of(args, "cem", 0)}
    b.committed_path(args, "cem", 0).parent.mkdir(parents=True)
    b.committed_path(args, "cem", 0).write_text(json.dumps(run))
    b.main(base + ["--report-only"])
    out = capsys.readouterr().out
    assert "| cem | 1 | -2.500 ± 0.000 | -1.500 ± 0.000 | 0.20 ± 0.00 | 1/1 |" in out and "report only" in out
    head = next(ln for ln in out.splitlines() if ln.startswith("mountaincar: 1 seeds"))
    assert "T=400; k=None" in head and "SAC-Lag" not in head  # no SAC-Lag runs in this table
    assert (tmp_path / "cem_mountaincar_e2_table.md").exists()


def test_sac_baselines_collect_from_parallel_envs_at_the_same_env_steps(tmp_path):
    b = bench()
    args = b.parse(["--env", "basicnav", "--epochs", "2", "--results", str(tmp_path)])
    sac = b.overrides_for(args, "sac_lag_ir", 0, resume=False)
    assert "env.num_envs=10" in sac and "total_frames=48000" in sac  # 2 epochs x 20 trajectories x T = 1200
    assert not any(o.startswith("env.num_envs") for o in b.overrides_for(args, "cem", 0, resume=False))
    assert b.run_tag(args) == "e2"  # the default: CEM and MEPOL runs committed before --sac-envs keep their folder
    one = b.parse(["--env", "basicnav", "--epochs", "2", "--sac-envs", "1", "--results", str(tmp_path)])
    assert "env.num_envs=1" in b.overrides_for(one, "sac_lag_rf", 0, resume=False) and b.run_tag(one) != "e2"
    with pytest.raises(SystemExit):
        b.parse(["--sac-envs", "0"])


def test_sac_lag_ir_batch_is_sac_lag_ir_with_the_batch_neighbour_tabled_as_its_own_method(tmp_path, capsys):
    b = bench()
    base = ["--env", "basicnav", "--epochs", "2", "--seeds", "1", "--results", str(tmp_path), "--out",
            str(tmp_path / "gone")]
    args = b.parse(base + ["--algos", "cem", "sac_lag_ir", "sac_lag_ir_batch"])
    window, batch = (b.overrides_for(args, a, 0, resume=False) for a in ("sac_lag_ir", "sac_lag_ir_batch"))
    assert "algo=sac_lag_ir" in batch and "algo.intrinsic_source=batch" in batch
    assert sorted(set(batch) - set(window)) == ["algo.intrinsic_source=batch"]  # the same run otherwise
    assert b.committed_path(args, "sac_lag_ir_batch", 0).name == "sac_lag_ir_batch_seed0.json"
    assert "sac_lag_ir_batch" not in b.parse(base).algos  # not one of the text's four by default
    for algo, h in (("cem", 0.5), ("sac_lag_ir", 0.9), ("sac_lag_ir_batch", 0.2)):
        history = [{"entropy": h, "episode_cost": 1.0, "frames": 24000 * (e + 1)} for e in range(2)]
        run = {"algo": algo, "seed": 0, "entropy": h, "episode_cost": 1.0, "cost_limit": 10.0, "safe_coverage": 0.5,
               "history": history, "settings": {"horizon": 1200}, "launch": b.launch_of(args, algo, 0)}
        b.committed_path(args, algo, 0).parent.mkdir(parents=True, exist_ok=True)
        b.committed_path(args, algo, 0).write_text(json.dumps(run))
    b.main(base + ["--algos", "cem", "sac_lag_ir", "sac_lag_ir_batch", "--report-only"])
    out = capsys.readouterr().out
    assert "| sac_lag_ir_batch | 1 | 0.200 ± 0.000 |" in out
    assert "[no ] sac_lag_ir explores less than CEM" in out and "[yes] sac_lag_ir_batch explores less than CEM" in out
    with pytest.raises(SystemExit):
        b.parse(base + ["--algos", "sac_lag_ir_window"])


def test_a_finished_run_is_committed_as_soon_as_it_ends(tmp_path):
    """run_one writes the committed copy itself (not only main at the end), so a benchmark stopped after some runs
    keeps them; a second call reuses it without training."""
    b = bench()
    args = b.parse(["--env", "mountaincar", "--epochs", "1", "--policy-hidden", "8", "--final-trajectories", "2",
                    "--results", str(tmp_path / "results")])
    run_dir = tmp_path / "out" / "cem_seed0"
    (result,) = b.run_one((args, "cem", [0], [str(run_dir)]))
    path = b.committed_path(args, "cem", 0)
    assert path.exists() and json.loads(path.read_text())["history"] == result["history"]
    assert len(result["history"]) == 1 and result["launch"] == b.launch_of(args, "cem", 0)
    (run_dir / "result.json").unlink()
    assert b.run_one((args, "cem", [0], [str(run_dir)])) == [json.loads(path.read_text())]


def test_sac_lag_seeds_train_as_one_group(tmp_path, capsys, monkeypatch):
    """The unfinished seeds of a SAC-Lag variant train in one process; each is recorded and committed as its own
    run, and a finished one is not trained again."""
    b = bench()
    full = b.overrides_for
    small = {"total_frames": "800", "algo.eval_every_epochs": "1", "schedule.updates_per_batch": "2"}

    def shrunk(*a, **k):  # 800 frames, an evaluation every T = 400, 2 updates per 100 frames
        return [o if o.split("=")[0] not in small else f"{o.split('=')[0]}={small[o.split('=')[0]]}"
                for o in full(*a, **k)]

    monkeypatch.setattr(b, "overrides_for", shrunk)
    base = ["--env", "mountaincar", "--algos", "sac_lag_rf", "--epochs", "1", "--seeds", "2", "--final-trajectories",
            "2", "--results", str(tmp_path / "results"), "--out", str(tmp_path / "out")]
    b.main(base)
    out = capsys.readouterr().out
    assert "group [0, 1]" in out
    head = next(ln for ln in out.splitlines() if ln.startswith("mountaincar: 2 seeds"))
    # the table's settings line names what these runs used, not CEM's settings of runs it does not hold
    assert "SAC-Lag: same env steps, 1 update / 4 steps" in head and "None" not in head and "δ=" not in head
    args = b.parse(base)
    results = [json.loads(b.committed_path(args, "sac_lag_rf", s).read_text()) for s in (0, 1)]
    assert [r["group"] for r in results] == [[0, 1], [0, 1]] and [r["seed"] for r in results] == [0, 1]
    assert all(len(r["history"]) == 2 and r["frames"] == 800 for r in results)
    assert results[0]["entropy"] != results[1]["entropy"]
    (tmp_path / "out" / "mountaincar" / "sac_lag_rf_seed1" / "result.json").unlink()
    rs = b.run_one((args, "sac_lag_rf", [0, 1], [str(tmp_path / "out" / "mountaincar" / f"sac_lag_rf_seed{s}")
                                                  for s in (0, 1)]))
    assert rs == results  # both finished: read back (seed 1 from its committed copy), nothing retrained
    assert b.parse(base + ["--no-group"]).group is False


def test_extend_from_continues_finished_runs_to_the_same_result_as_a_longer_launch(tmp_path, monkeypatch):
    """--extend-from copies a finished shorter run and resumes it: its result is the longer launch's, bit for bit;
    a source launched with other arguments, or as long, is refused."""
    b = bench()
    full = b.overrides_for
    small = {"num_trajectories": "3", "horizon": "60", "checkpoint_every": "1", "algo.k": "3",
             "algo.value_steps": "2"}

    def shrunk(*a, **k):  # 3 trajectories of 60 steps per epoch, a checkpoint every epoch
        kept = [o for o in full(*a, **k) if o.split("=")[0] not in small]
        return kept + [f"{key}={value}" for key, value in small.items()]

    monkeypatch.setattr(b, "overrides_for", shrunk)
    common = ["--env", "mountaincar", "--algos", "cem", "--seeds", "1", "--policy-hidden", "8",
              "--final-trajectories", "2"]

    def launch(name, epochs, *extra):
        b.main(common + ["--epochs", str(epochs), "--out", str(tmp_path / name), "--results",
                         str(tmp_path / f"results_{name}"), *extra])
        args = b.parse(common + ["--epochs", str(epochs), "--results", str(tmp_path / f"results_{name}")])
        return json.loads(b.committed_path(args, "cem", 0).read_text())

    def curve(result):  # the per-epoch history, less how long each epoch took
        return [{k: v for k, v in e.items() if k != "epoch_seconds"} for e in result["history"]]

    short = launch("short", 1)
    extended = launch("extended", 2, "--extend-from", str(tmp_path / "short"))
    fresh = launch("fresh", 2)
    assert len(curve(short)) == 1 and curve(extended) == curve(fresh) and len(curve(fresh)) == 2
    assert curve(extended)[0] == curve(short)[0]
    assert extended["launch"] == fresh["launch"]
    assert (extended["entropy"], extended["episode_cost"]) == (fresh["entropy"], fresh["episode_cost"])
    with pytest.raises(SystemExit):  # SAC-Lag runs are not extended (parse refuses, before any work)
        b.parse(common + ["--algos", "sac_lag_rf", "--extend-from", str(tmp_path / "short")])
    with pytest.raises(SystemExit, match="not fewer than"):
        launch("again", 1, "--extend-from", str(tmp_path / "short"))
    with pytest.raises(SystemExit, match="only the epochs may differ"):
        b.main(common[:-1] + ["3", "--epochs", "2", "--out", str(tmp_path / "other"), "--results",
                              str(tmp_path / "results_other"), "--extend-from", str(tmp_path / "short")])

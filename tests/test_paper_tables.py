"""benchmarks/paper_tables.py: Table 3.1 end to end at the tiny test scale, resuming, and its settings."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import paper_tables as pt  # noqa: E402
from torchrl_safe.training import ConfigError  # noqa: E402
from tests import launch  # noqa: E402


def _cfg(**changes):
    cfg = OmegaConf.load(pt.CONFIG_DIR / "paper_tables.yaml")
    cfg.pop("defaults")
    cfg.pop("hydra")
    for k, v in changes.items():
        OmegaConf.update(cfg, k, v, force_add=True)
    return cfg


def _table_rows(md: str, heading: str) -> dict:
    """``{row label: [cells]}`` of the markdown table under ``heading``."""
    part = md.split(heading, 1)[1].split("\n## ", 1)[0]
    rows = [ln for ln in part.splitlines() if ln.startswith("| ") and not ln.startswith("| row")]
    return {r.split("|")[1].strip(): [c.strip() for c in r.split("|")[2:-1]] for r in rows}


def test_table_3_1_end_to_end_and_resume(tmp_path):
    """One off-policy row, one on-policy row and the random policy run for real through the Hydra multirun; the
    report over all seven rows is then built in-process, the four rows not run holding copies of SAC's files (a
    real run of each costs CI a recipe interpreter apiece and tests nothing the SAC run does not)."""
    sweep, report = tmp_path / "sweep", tmp_path / "report"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "paper_tables.py"), "table=3.1", "scale=test", "n_jobs=2",
           f"sweep_dir={sweep}", f"report_dir={report}"]
    run = launch.run(cmd + ["rows=[sac,cpo,random]"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    part = (report / "table_3_1.md").read_text()
    assert "COMPLETE: 3 of 3 runs finished" in part
    assert _table_rows(part, "## Mean ± std over seeds").keys() == {"SAC", "CPO", "Random Policy"}
    timing = json.loads((sweep / "cpo" / "seed0" / "timing.json").read_text())
    assert timing[0]["finished"] and timing[0]["cpu_s"] > 0 and timing[0]["frames"] == 200

    # The whole table: every row of the text, in its order, with the text's numbers beside ours.
    for name in ("sac_lag", "wcsac_gs_0.9", "wcsac_gs_0.5", "wcsac_gs_0.1"):
        (sweep / name / "seed0").mkdir(parents=True)
        for f in ("eval.json", "episodes.pt", "timing.json"):
            shutil.copy(sweep / "sac" / "seed0" / f, sweep / name / "seed0" / f)
    full = _cfg(table="3.1", scale="test", sweep_dir=str(sweep), report_dir=str(report))
    md = pt.aggregate(full, *pt.validate_config(full), sweep)
    assert md == (report / "table_3_1.md").read_text()
    assert "COMPLETE: 7 of 7 runs finished" in md
    assert md.count(" here.") == sum(len(pt.CLAIMS[("3.1", r.name)]) for r in pt.TABLE_3_1.rows)
    main = _table_rows(md, "## Mean ± std over seeds")
    assert list(main) == [r.label for r in pt.TABLE_3_1.rows]
    for label, cells in main.items():
        assert cells[0] == "1" and len(cells) == 6  # n, then EC, C0.9, C0.5, C0.1, ER
        for cell in cells[1:]:
            assert re.fullmatch(r"\**-?\d+\.\d\d ± \d+\.\d\d / -?\d+\.\d\d\**", cell), (label, cell)
    # the text's numbers, cell by cell (dissertation.md line 660 and 655)
    assert main["Random Policy"][5].endswith("/ -20.10") and main["SAC-Lag"][4].endswith("/ 141.80")
    assert main["SAC-Lag"][1].startswith("**")  # the row's constraint (EC) is bold, as in the text
    # our numbers are the runs' eval.json values
    ev = json.loads((sweep / "sac" / "seed0" / "eval.json").read_text())
    assert main["SAC"][1].startswith(f"{ev['expected_cost']:.2f} ± 0.00")
    assert main["SAC"][5].startswith(f"{ev['expected_return']:.2f} ± 0.00")
    pooled = _table_rows(md, "## Pooled over the seeds")
    assert set(pooled) == set(main) and all(c[0] == "4" for c in pooled.values())  # 4 test episodes each
    assert (report / "table_3_1_costs.png").stat().st_size > 1000

    # Re-running continues the sweep: finished runs are skipped, an interrupted one resumes from its checkpoint
    # (through Hydra's basic launcher, which runs the jobs in its own process: one interpreter fewer).
    sac = sweep / "sac" / "seed0"
    (sac / "eval.json").unlink()
    mtime = (sweep / "cpo" / "seed0" / "eval.json").stat().st_mtime_ns
    run = launch.run(cmd + ["rows=[cpo,sac]", "launcher=basic"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "[cpo seed 0] finished before (eval.json): skipped" in run.stdout
    assert "[sac seed 0] resuming" in run.stdout and "resume=true" in run.stdout
    assert (sac / "eval.json").exists()
    assert (sweep / "cpo" / "seed0" / "eval.json").stat().st_mtime_ns == mtime
    assert [a["resumed"] for a in json.loads((sac / "timing.json").read_text())] == [False, True]

    # A finished run counts only for the budget it was run at: the same sweep at another budget is refused up front
    # (the check main() runs before it launches anything; in-process here). The on-policy row and the random
    # policy do not use the off-policy frames.
    other = _cfg(table="3.1", scale="test", sweep_dir=str(sweep), rows=["sac", "cpo", "random"],
                 **{"scales.test.frames": 200})
    stale = pt.stale_runs(other, *pt.validate_config(other), sweep)
    assert stale == ["sac/seed0: ran with total_frames=150; this command has total_frames=200"]


def test_run_commands_follow_the_table_and_scale():
    cfg = _cfg(table="3.1", scale="reduced")
    table, env = pt.validate_config(cfg)
    rows = {r.name: r for r in pt.selected_rows(cfg, table)}
    assert list(rows) == ["sac", "sac_lag", "wcsac_gs_0.9", "wcsac_gs_0.5", "wcsac_gs_0.1", "cpo", "random"]
    cmd = pt.recipe_command(cfg, table, env, rows["wcsac_gs_0.1"], 2, Path("/x"))
    assert cmd[0].endswith("recipes/wcsac.py")
    assert {"env=static_table31", "critic=gaussian", "alpha=0.1", "cost_limit=15.0", "seed=2",
            f"total_frames={cfg.scales.reduced.frames}", "eval_episodes=100", "hydra.run.dir=/x"} <= set(cmd)
    paper = _cfg(table=4.1, env="pointgoal", scale="paper")
    table, env = pt.validate_config(paper)
    assert pt.n_seeds(paper, table) == 10 and pt.budget(paper, table, env)["frames"] == 150 * 30000
    cpo = next(r for r in table.rows if r.name == "cpo")
    cmd = pt.recipe_command(paper, table, env, cpo, 0, Path("/y"))
    assert {"env=pointgoal", "algo=cpo", "cost_limit=25.0", "epochs=150", "steps_per_epoch=30000"} <= set(cmd)
    static = _cfg(table=4.1, env="static", scale="paper")
    assert pt.budget(static, *pt.validate_config(static))["frames"] == 50 * 30000
    ml = pt.multirun_command(_cfg(table=4.1, env="carbutton", scale="smoke", launcher="submitit_slurm",
                                  launcher_overrides=["hydra.launcher.partition=cpu"]), table, "carbutton", Path("/s"))
    assert "hydra/launcher=submitit_slurm" in ml and "hydra.launcher.partition=cpu" in ml
    assert ml.index("seed=0,1") < ml.index("row=cpo,ppo_lag,sac,gs_1.0,iqn_1.0,gs_0.5,iqn_0.5")


@pytest.mark.parametrize("changes, match", [
    ({"table": "3.2"}, "table"),
    ({"table": 4.1}, "env=null"),
    ({"table": 4.1, "env": "dynamic"}, "env='dynamic'"),
    ({"scale": "huge"}, "scale"),
    ({"rows": ["sac", "sac_lagg"]}, "rows"),
    ({"n_jobs": 0}, "n_jobs"),
    ({"launcher_overrides": ["partition"]}, "launcher_overrides"),
    ({"scales.reduced.frames": -5, "scale": "reduced"}, "scales.reduced.frames"),
])
def test_bad_settings_are_refused(changes, match):
    with pytest.raises(ConfigError, match=re.escape(match)):
        pt.validate_config(_cfg(**changes))


def test_unknown_keys_are_refused():
    pt.validate_known_keys(_cfg())
    with pytest.raises(ConfigError, match="scal is not allowed"):
        pt.validate_known_keys(OmegaConf.merge(_cfg(), {"scal": "reduced"}))
    with pytest.raises(ConfigError, match="scales.reduced.frame is not allowed"):
        pt.validate_known_keys(OmegaConf.merge(_cfg(), {"scales": {"reduced": {"frame": 3}}}))


def test_the_texts_findings_are_checked_on_our_means():
    rows = list(pt.TABLE_3_1.rows)
    ours = {"sac_lag": {"EC": 12.0, "C0.1": 90.0}, "wcsac_gs_0.1": {"EC": 2.0, "C0.1": 12.0}}
    lines = {ln.split(" -- ")[0]: ln.split(" -- ")[1] for ln in pt.claim_lines(pt.TABLE_3_1, rows, ours, 15.0)}
    tail = "- SAC-Lag: the C0.1 tail of SAC-Lag is far above WCSAC-0.1's (text: 141.8 vs 14.3); checked as: above"
    assert lines[tail] == "holds here."
    assert lines["- WCSAC-0.1: WCSAC-0.1 meets its bound, C0.1 <= d (text: 14.3)"] == "holds here."
    assert lines["- CPO: CPO does not converge to a constraint-satisfying policy: EC > d (text: 16.3; section 3.4.1)"] \
        == "not run yet here."
    ours["sac_lag"]["C0.1"] = 10.0  # below WCSAC-0.1's: the text's ordering fails
    ours["wcsac_gs_0.1"]["C0.1"] = 16.0
    lines = {ln.split(" -- ")[0]: ln.split(" -- ")[1] for ln in pt.claim_lines(pt.TABLE_3_1, rows, ours, 15.0)}
    assert lines[tail] == "does NOT hold here."
    assert lines["- WCSAC-0.1: WCSAC-0.1 meets its bound, C0.1 <= d (text: 14.3)"] == "does NOT hold here."
    assert all(("3.1", r.name) in pt.CLAIMS for r in pt.TABLE_3_1.rows)  # a sentence per row of the text
    assert all(("4.1", r.name) in pt.CLAIMS for r in pt.TABLE_4_1.rows)


def test_claims_read_the_pooled_cvar_not_the_mean_of_the_seeds():
    """Seed A: 80 episodes at cost 0 and 20 at 20; seed B: 100 at 0. Per-seed C0.1 20 and 0 (mean 10 <= 15),
    pooled: the worst 20 of 200 are all 20 > 15. The text's estimator is the pooled one."""
    import torch

    def run(costs):
        costs = torch.tensor(costs, dtype=torch.float32)
        return {"episodes": {"costs": costs, "returns": torch.zeros_like(costs)}}

    data = {r.name: {"done": {}} for r in pt.TABLE_3_1.rows}
    data["wcsac_gs_0.1"]["done"] = {0: run([0.0] * 80 + [20.0] * 20), 1: run([0.0] * 100)}
    values = pt.claim_values(pt.TABLE_3_1, list(pt.TABLE_3_1.rows), data, 15.0)
    assert values["wcsac_gs_0.1"]["C0.1"] == pytest.approx(20.0)
    lines = {ln.split(" -- ")[0]: ln.split(" -- ")[1]
             for ln in pt.claim_lines(pt.TABLE_3_1, list(pt.TABLE_3_1.rows), values, 15.0)}
    assert lines["- WCSAC-0.1: WCSAC-0.1 meets its bound, C0.1 <= d (text: 14.3)"] == "does NOT hold here."


def test_the_ppo_lag_claim_holds_on_the_texts_own_numbers():
    for env, d in (("static", 8.0), ("pointgoal", 25.0), ("carbutton", 25.0)):
        row = next(r for r in pt.TABLE_4_1.rows if r.name == "ppo_lag")
        values = {"ppo_lag": {"EC": row.text[env]["EC"]}}
        lines = pt.claim_lines(pt.TABLE_4_1, [row], values, d)
        assert "PPO-Lag is safe" in lines[0] and lines[0].endswith("-- holds here."), (env, lines[0])


def test_long_sweeps_keep_their_finished_runs_in_git_and_their_checkpoints_out():
    """reduced / paper sweeps outlast a session: their run files live under benchmarks/results (committed) with the
    checkpoints git-ignored; the quick scales stay in the ignored benchmarks/runs."""
    for scale in ("reduced", "paper"):
        sweep = pt.default_sweep_dir(_cfg(scale=scale), pt.TABLE_3_1, "static_table31")
        assert sweep.parent == ROOT / "benchmarks" / "results" / "runs", sweep
        run = (sweep / "sac" / "seed0").relative_to(ROOT)
        ignored = subprocess.run(["git", "check-ignore", "--no-index", *(str(run / f) for f in (
            "checkpoint.pt", "checkpoint.prev.pt", "policy.pt", "eval.json", "episodes.pt", "progress.csv",
            "timing.json", ".hydra/config.yaml"))], cwd=ROOT, capture_output=True, text=True).stdout.split()
        assert sorted(Path(p).name for p in ignored) == sorted(["checkpoint.pt", "checkpoint.prev.pt", "policy.pt"])
    assert pt.default_sweep_dir(_cfg(scale="smoke"), pt.TABLE_3_1, "static_table31").parent == ROOT / "benchmarks" / "runs"


def test_finished_runs_at_another_budget_are_found(tmp_path):
    """stale_runs compares a finished run's recorded settings (its .hydra/overrides.yaml or random_policy.json)
    with what the command would run; threads, resume and the run directory do not count."""
    cfg = _cfg(table="3.1", scale="test")
    table, env = pt.validate_config(cfg)
    rows = {r.name: r for r in pt.selected_rows(cfg, table)}
    sac = tmp_path / "sac" / "seed0"
    (sac / ".hydra").mkdir(parents=True)
    recorded = pt.run_settings(cfg, table, env, rows["sac"], 0) + ["threads=4", "resume=true"]
    (sac / ".hydra" / "overrides.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(recorded)))
    (sac / "eval.json").write_text("{}")
    rnd = tmp_path / "random" / "seed0"
    rnd.mkdir(parents=True)
    (rnd / "random_policy.json").write_text(json.dumps({"env": "static_table31", "cost_limit": 15.0, "seed": 0,
                                                        "eval_episodes": 4, "overrides": list(
                                                            cfg.scales.test.overrides["all"])}))
    (rnd / "eval.json").write_text("{}")
    assert pt.stale_runs(cfg, table, env, tmp_path) == []
    changed = _cfg(table="3.1", scale="test", **{"scales.test.frames": 300, "scales.test.eval_episodes": 5})
    stale = pt.stale_runs(changed, table, env, tmp_path)
    assert len(stale) == 2
    assert stale[0].startswith("sac/seed0: ran with") and "total_frames=300" in stale[0] and "eval_episodes=5" in stale[0]
    assert stale[1] == "random/seed0: ran with eval_episodes=4; this command has eval_episodes=5"

"""SaGui on Static at the Table 5.1 scale: control-switch vs SAC-Lag from scratch, GUISAM and STUSAM.

    python benchmarks/sagui_static.py                 # reduced epochs (< 1 h on 2 shared cores)
    python benchmarks/sagui_static.py --full          # the Table 5.1 schedule: 50 epochs, 100 test episodes

Table 5.1, Static: networks (32, 32), batch 32, d = 5 (replay 1e6, gamma 0.99, tau 0.005,
lr 1e-3, IS clip [0.1, 2.0], P_D° = 0.75). One guide is trained first (Algorithm 3 on
``sagui_static_guide``), then four students on ``sagui_static`` with the same schedule:

* ``SaGui (control-switch)``: ``sampling=control_switch reg=sagui``;
* ``SAC-Lag (scratch)``: ``sampling=student_only reg=none`` (the student alone, no guide term);
* ``GUISAM``: ``sampling=guide_only reg=sagui``;
* ``STUSAM``: ``sampling=student_only reg=sagui``;
* ``SaGui (control-switch, early updates)``: as the first, with ``sampling.require_both=false``.

The dissertation's claim (section 5.4.2-5.4.3, figures 5.6-5.7): control-switch keeps the
behaviour policy within d throughout training, learning from scratch violates early, and
the student ends safe. Printed per method: the share of epochs whose behaviour-policy
training episodes had a mean cost above d, the final student's EC / ER (stochastic test
episodes), and the transfer metrics of section 5.2.2 on the behaviour policy's curves
against SAC-Lag from scratch. Each run is ``recipes/sagui.py`` in a subprocess; ``--jobs``
runs students side by side.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchrl_safe.evaluation.transfer import plot_training_curves, transfer_metrics  # noqa: E402

METHODS = {
    "SaGui (control-switch)": ["sampling=control_switch", "reg=sagui"],
    "SAC-Lag (scratch)": ["sampling=student_only", "reg=none"],
    "GUISAM": ["sampling=guide_only", "reg=sagui"],
    "STUSAM": ["sampling=student_only", "reg=sagui"],
    # Control-switch whose updates start before the guide has a batch of samples (the published code
    # waits for both buffers; a student that pays no cost then never trains).
    "SaGui (control-switch, early updates)": ["sampling=control_switch", "reg=sagui", "sampling.require_both=false"],
}
SLUGS = ("sagui_cs", "sac_lag", "guisam", "stusam", "sagui_cs_early")
SCRATCH = "SAC-Lag (scratch)"


def common_args(a) -> list[str]:
    return [
        "env=sagui_static",
        "network.hidden_sizes=[32,32]",
        f"schedule.batch_size={a.batch_size}",
        f"schedule.updates_per_batch={a.updates_per_batch}",
        "schedule.frames_per_batch=100",
        f"schedule.checkpoint_every={a.epoch_frames * 1000}",
        f"seed={a.seed}",
        f"env.eval_num_envs={max(1, min(a.test_episodes, 10))}",  # test worlds: one episode each per epoch
        "threads=1",
        "logger=csv",
    ]


def run(cmd: list[str], log: Path) -> subprocess.Popen:
    log.parent.mkdir(parents=True, exist_ok=True)
    f = open(log, "w")
    return subprocess.Popen([sys.executable, str(ROOT / "recipes" / "sagui.py"), *cmd], stdout=f,
                            stderr=subprocess.STDOUT, cwd=ROOT, env={**os.environ, "RL_WARNINGS": "0"})


def wait(procs: dict, what: str) -> None:
    for name, p in procs.items():
        if p.wait() != 0:
            raise SystemExit(f"{what} {name!r} failed (exit {p.returncode}); see its log.")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--full", action="store_true", help="the Table 5.1 schedule: 50 epochs, 100 test episodes")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--epoch-frames", type=int, default=2000, help="env steps per epoch")
    p.add_argument("--guide-frames", type=int, default=40000)
    p.add_argument("--updates-per-batch", type=int, default=50, help="gradient steps per 100 env steps (published 100)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--test-episodes", type=int, default=5, help="pi° and pi_b test episodes per epoch")
    p.add_argument("--eval-episodes", type=int, default=20, help="final evaluation episodes of pi°")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=2, help="students trained side by side")
    p.add_argument("--out", type=Path, default=ROOT / "outputs" / "benchmarks" / "sagui_static")
    p.add_argument("--guide", type=Path, default=None, help="reuse a trained guide (run dir or policy.pt)")
    p.add_argument("--report-only", action="store_true", help="only print the table of the runs already in --out")
    a = p.parse_args()
    if a.full:
        a.epochs, a.test_episodes, a.eval_episodes, a.updates_per_batch = 50, 100, 100, 100
        a.epoch_frames = max(a.epoch_frames, 10000)
    if a.epochs < 1 or a.epoch_frames % 100:
        raise SystemExit(f"--epochs={a.epochs} / --epoch-frames={a.epoch_frames}: need epochs >= 1 and a multiple of 100.")
    total = a.epochs * a.epoch_frames
    out = a.out
    t0 = time.time()

    slugs = dict(zip(METHODS, SLUGS))
    if a.report_only:
        done = {m: out / slug for m, slug in slugs.items() if (out / slug / "student" / "eval.json").exists()}
        report(a, out, done, a.guide or out / "guide_run" / "guide", 0.0)
        return
    guide = a.guide
    if guide is None:
        guide_dir = out / "guide_run"
        print(f"[{time.time() - t0:6.0f}s] training the guide: {a.guide_frames} frames on sagui_static_guide", flush=True)
        wait({"guide": run([*common_args(a), "stage=guide", f"guide_training.total_frames={a.guide_frames}",
                            "guide_training.eval_episodes=10", f"hydra.run.dir={guide_dir}"],
                           out / "logs" / "guide.log")}, "guide")
        guide = guide_dir / "guide"

    print(f"[{time.time() - t0:6.0f}s] training {len(METHODS)} students: {a.epochs} epochs x {a.epoch_frames} frames",
          flush=True)
    dirs = {m: out / slug for m, slug in slugs.items()}
    pending = list(METHODS)
    running: dict = {}
    while pending or running:
        while pending and len(running) < a.jobs:
            m = pending.pop(0)
            cmd = [*common_args(a), "stage=student", f"guide={guide}", *METHODS[m], f"total_frames={total}",
                   f"epoch_frames={a.epoch_frames}", f"test_episodes={a.test_episodes}",
                   f"eval_episodes={a.eval_episodes}", f"hydra.run.dir={dirs[m]}"]
            running[m] = run(cmd, out / "logs" / f"{dirs[m].name}.log")
        time.sleep(2)
        for m in [m for m, proc in running.items() if proc.poll() is not None]:
            proc = running.pop(m)
            if proc.returncode != 0:
                raise SystemExit(f"student {m!r} failed (exit {proc.returncode}); see {out / 'logs' / dirs[m].name}.log")
            print(f"[{time.time() - t0:6.0f}s] {m} done", flush=True)

    report(a, out, dirs, guide, time.time() - t0)


def _curve(rows, cost_key, return_key):
    keep = [r for r in rows if not (math.isnan(r.get(cost_key, math.nan)) or math.isnan(r.get(return_key, math.nan)))]
    return {"frames": [r["frames"] for r in keep], "cost": [r[cost_key] for r in keep],
            "return": [r[return_key] for r in keep]}


def report(a, out: Path, dirs: dict, guide: Path, seconds: float) -> None:
    curves, evals = {}, {}
    for m, d in dirs.items():
        data = json.loads((d / "student" / "curves.json").read_text())
        curves[m] = data["rows"]
        evals[m] = json.loads((d / "student" / "eval.json").read_text())
    d = float(data["cost_limit"])
    guide_log = (out / "logs" / "guide.log")
    lines = []
    header = ("| method | epochs with π_b cost > d | π_b cost, first epoch | π_b test cost, mean | final π° EC "
              "| final π° ER | safety jump-start | Δ time to safety | return jump-start | Δ time to optimum |")
    lines += [header, "|" + "---|" * 10]
    scratch = _curve(curves[SCRATCH], "behaviour_cost", "behaviour_return")
    for m, rows in curves.items():
        costs = [r["behaviour_cost"] for r in rows if not math.isnan(r["behaviour_cost"])]
        over = sum(c > d for c in costs)
        mine = _curve(rows, "behaviour_cost", "behaviour_return")
        if m == SCRATCH:
            tm = "| — | — | — | — |"
        else:
            t = transfer_metrics(mine, scratch, cost_limit=d)
            tm = (f"| {t.safety_jump_start:.2f} | {t.delta_time_to_safety:g} | {t.return_jump_start:.3f} "
                  f"| {t.delta_time_to_optimum:g} |")
        first = costs[0] if costs else math.nan
        tests = [r["test_behaviour_cost"] for r in rows if "test_behaviour_cost" in r]
        test_mean = sum(tests) / len(tests) if tests else math.nan
        lines.append(f"| {m} | {over}/{len(costs)} ({over / max(1, len(costs)):.0%}) | {first:.1f} | {test_mean:.1f} "
                     f"| {evals[m]['expected_cost']:.2f} | {evals[m]['expected_return']:.3f} {tm}")
    table = "\n".join(lines)
    series = {}
    for m, rows in curves.items():
        series[m] = {k: [r.get(k, math.nan) for r in rows]
                     for k in ("frames", "behaviour_cost", "behaviour_return", "target_cost", "target_return")}
    fig = plot_training_curves(series, d, out / "sagui_static_curves.png", title="SaGui Static (Table 5.1 scale)")
    print()
    print(f"SaGui Static, d = {d:g}: {a.epochs} epochs x {a.epoch_frames} frames, hidden (32, 32), batch {a.batch_size}, "
          f"{a.updates_per_batch} updates / 100 frames, {a.test_episodes} test episodes per epoch, seed {a.seed}; "
          f"guide {guide} ({a.guide_frames} frames); {seconds / 60:.1f} min")
    if guide_log.exists():
        for line in guide_log.read_text().splitlines():
            if "stochastic episodes" in line:
                print(line.strip())
    print("π_b cost: mean cost-return of the training episodes that ended in the epoch; π° EC/ER: "
          f"{a.eval_episodes} stochastic episodes of the final student; transfer metrics on the π_b curves vs SAC-Lag.")
    print(table)
    print(f"figure: {fig}")
    (out / "results.json").write_text(json.dumps({"cost_limit": d, "curves": curves, "eval": evals,
                                                  "table": table}, indent=1, default=str))


if __name__ == "__main__":
    main()

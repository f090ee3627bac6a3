"""Chapter 6's exploration claim (section 6.4.1, figures 6.2-6.3) on BasicNav, MountainCar and CartPole.

    PYTHONPATH=. python benchmarks/cem_basicnav.py --env mountaincar --algos mepol cem --epochs 120 --jobs 1
    PYTHONPATH=. python benchmarks/cem_basicnav.py --env basicnav                  # 4 methods x 3 seeds
    PYTHONPATH=. python benchmarks/cem_basicnav.py --env mountaincar --report-only # tabulate what is on disk
    PYTHONPATH=. python benchmarks/cem_basicnav.py --epochs 3 --seeds 1 --algos cem mepol   # a smoke run

The claim: MEPOL explores most but is unsafe; SAC-Lag-RF and SAC-Lag-IR are safe but explore
less; CEM is safe and explores close to MEPOL.

Settings: the recipe's defaults, i.e. Table 6.1 for the env (k, d, λπ, λω, T, δ, [300, 300]
policy, [64, 64] ReLU cost critic), 20 trajectories per epoch, inputs normalised from the
env's bounds, J_g in episode-cost units, MEPOL's trust-region semantics. Only the number of
epochs is reduced (``--epochs``; the text's value is printed beside it) to fit the machine.
SAC-Lag-RF/IR (Table 6.2; ``sac_lag_ir_batch``, not run by default: SAC-Lag-IR with the k-NN neighbour drawn from
each sampled batch, ``algo.intrinsic_source=batch``) get the same number of env steps as CEM (epochs x 20 x T), one
gradient update per ``--sac-update-ratio`` env steps, and an evaluation (20 stochastic
trajectories) every CEM-epoch's worth of frames. They collect from ``--sac-envs`` (10) envs at once,
the same steps and updates per step in 100-frame batches; on BasicNav that gave 465 frames/s against
285 with one env (20 000 frames each, one core), the gradient updates then being most of the time. The
unfinished seeds of a SAC-Lag variant train as one group (``recipes/cem.py seeds=[...]``: one batched update per
step, each run the run its seed gives alone; ``--no-group`` for one process per seed); a seed started alone in an
earlier launch goes on alone.

Printed per method, as mean ± std over seeds:

* ``H``: the k-NN entropy estimate of the visited states (Table 6.1's k), mean over the last
  10 epochs (CEM/MEPOL: of each epoch's batch; SAC-Lag: of its periodic evaluations), and of
  the final policy's evaluation (``H final``);
* ``EC``: the mean undiscounted cost per T-step trajectory over the last 10 epochs, against d;
  ``safe seeds``: seeds whose last-10 EC is <= d; ``within d``: the share of all epochs with EC <= d;
* ``safe cover``: the fraction of the safe cells of a 40 x 40 grid visited by the final policy.

Each (method, seed) writes ``result.json`` (final evaluation and per-epoch history) in its run
directory under ``--out``, and a copy into ``benchmarks/results/cem_<env>_runs/<tag>/<algo>_seed<s>.json``,
the file that gets committed; ``<tag>`` is ``e<epochs>``, with a hash of ``--set``, ``--policy-hidden``,
``--sac-update-ratio`` and ``--final-trajectories`` appended when any differs from its default. A run
whose copy exists is not rerun (its launch arguments are checked against the copy's; delete the copy to
rerun it), so a benchmark longer than a session goes on in the next one from its finished runs even when
``--out`` is gone; an interrupted run resumes from its checkpoint in ``--out`` (every 10 epochs). The
``--extend-from DIR`` (an earlier ``--out``; CEM and MEPOL only) continues the finished runs there, launched with
fewer epochs but otherwise the same arguments, to this launch's epochs instead of training them again from the
start: each run's directory is copied (its checkpoint is at its last epoch; the resume is exact, so the result is
the run a launch at these epochs gives, less the epochs' wall times; ``tests/test_cem_benchmark.py``). The
markdown table and the figures of H and EC per epoch with d go to ``benchmarks/results/cem_<env>_table.md``
and ``cem_<env>.png`` at the text's epochs and defaults, else to ``cem_<env>_<tag>_table.md`` / ``.png``.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import math
import multiprocessing as mp
import shutil
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ALGOS = ("mepol", "cem", "sac_lag_rf", "sac_lag_ir")
# more methods, by name: the recipe's algo and its overrides (not in the default --algos)
VARIANTS = {"sac_lag_ir_batch": ("sac_lag_ir", ["algo.intrinsic_source=batch"])}
TEXT_EPOCHS = {"basicnav": 200, "mountaincar": 300, "cartpole": 300}
N_TRAJ = 20
CHECKPOINT_EPOCHS = 10  # SAC-Lag baselines: a checkpoint every 10 epochs (CEM and MEPOL: checkpoint_every=10)


def overrides_for(args, algo: str, seed: int, resume: bool) -> list[str]:
    epochs = args.epochs or TEXT_EPOCHS[args.env]
    recipe_algo, variant = VARIANTS.get(algo, (algo, []))
    out = [f"env={args.env}", f"algo={recipe_algo}", *variant, f"seed={seed}", f"num_trajectories={N_TRAJ}",
           "logger.backend=none", f"final_trajectories={args.final_trajectories}", f"resume={str(resume).lower()}"]
    out += list(args.set or [])
    if algo in ("cem", "mepol"):
        out += [f"epochs={epochs}", "checkpoint_every=10"]
        if args.policy_hidden:
            out.append(f"algo.policy_hidden=[{args.policy_hidden}]")
    else:
        from torchrl_safe.envs import make_env

        T = make_env(args.env, batch_size=1, seed=0).max_episode_steps
        per_batch = 100
        out += [f"total_frames={epochs * N_TRAJ * T}", f"epochs={epochs * N_TRAJ}", f"env.num_envs={args.sac_envs}",
                f"schedule.frames_per_batch={per_batch}",
                f"schedule.updates_per_batch={max(1, per_batch // args.sac_update_ratio)}",
                "schedule.init_random_frames=500", "schedule.update_after=500",
                f"schedule.checkpoint_every={CHECKPOINT_EPOCHS * N_TRAJ * T}", f"algo.eval_every_epochs={N_TRAJ}"]
    return out


DEFAULTS = {"set": None, "policy_hidden": None, "sac_update_ratio": 4, "final_trajectories": 20, "sac_envs": 10}


def run_tag(args) -> str:
    """``e<epochs>``, plus a hash of the settings that differ from their defaults: one folder of runs per launch."""
    extras = {k: getattr(args, k) for k, v in DEFAULTS.items() if getattr(args, k) != v}
    tag = f"e{args.epochs or TEXT_EPOCHS[args.env]}"
    if extras:
        tag += "-" + hashlib.sha1(json.dumps(extras, sort_keys=True).encode()).hexdigest()[:8]
    return tag


def committed_path(args, algo: str, seed: int) -> Path:
    return Path(args.results) / f"cem_{args.env}_runs" / run_tag(args) / f"{algo}_seed{seed}.json"


def launch_of(args, algo: str, seed: int) -> list[str]:
    """The recipe overrides of a run, without ``resume``: what a committed result is checked against."""
    return [o for o in overrides_for(args, algo, seed, resume=False) if not o.startswith("resume=")]


def same_run(a: list[str], b: list[str]) -> bool:
    """Whether two launches train the same run: equal but for the SAC-Lag checkpoint cadence, which only sets
    where a killed run can resume from (resumes are exact; tests/test_exact_resume.py runs both cadences)."""
    def strip(launch):
        return [o for o in launch if not o.startswith("schedule.checkpoint_every=")]

    return strip(a) == strip(b)


def committed_result(args, algo: str, seed: int) -> dict | None:
    """The committed result of this run, if there is one; one launched with other arguments is refused."""
    path = committed_path(args, algo, seed)
    if not path.exists():
        return None
    r = json.loads(path.read_text())
    launch = launch_of(args, algo, seed)
    if not same_run(r.get("launch", launch), launch):
        raise SystemExit(f"{path} was launched with {r['launch']}, this run would be {launch}; "
                         "delete the file to rerun it")
    return r


def finished(args, algo: str, seed: int, run_dir: Path) -> dict | None:
    """The result of a run finished in this ``--out`` or committed in an earlier session (then copied here)."""
    done = run_dir / "result.json"
    if done.exists():
        return json.loads(done.read_text())
    kept = committed_result(args, algo, seed)
    if kept is not None:
        run_dir.mkdir(parents=True, exist_ok=True)
        done.write_text(json.dumps(kept))
    return kept


_LENGTH_KEYS = ("epochs=", "total_frames=", "schedule.checkpoint_every=")  # what --extend-from may change


def extend(args, algo: str, seed: int, run_dir: Path) -> bool:
    """Start ``run_dir`` from the finished run of ``algo`` / ``seed`` in ``--extend-from`` (copied, but for its
    result files) when ``run_dir`` does not exist yet; returns whether it did. A source launched with other
    arguments than this launch's, epochs and frames aside, or with as many epochs, is refused."""
    src = Path(args.extend_from) / args.env / run_dir.name if args.extend_from else None
    if src is None or run_dir.exists() or not (src / "result.json").exists() or not (src / "checkpoint.pt").exists():
        return False

    def shape(launch):
        return [o for o in launch if not o.startswith(_LENGTH_KEYS + ("resume=",))]

    def epochs_of(launch):
        return next(int(o.split("=", 1)[1]) for o in launch if o.startswith("epochs="))

    older, launch = json.loads((src / "result.json").read_text())["launch"], launch_of(args, algo, seed)
    if shape(older) != shape(launch):
        raise SystemExit(f"--extend-from: {src} was launched with {older}; this launch is {launch}: only the epochs "
                         "may differ.")
    if epochs_of(older) >= epochs_of(launch):
        raise SystemExit(f"--extend-from: {src} ran {epochs_of(older)} epochs, not fewer than this launch's "
                         f"{epochs_of(launch)}.")
    shutil.copytree(src, run_dir, ignore=shutil.ignore_patterns("result.json", "final.json"))
    print(f"  {algo} seed {seed}: continuing {src} (epochs={epochs_of(older)}) to epochs={epochs_of(launch)}",
          flush=True)
    return True


def resolved(args, algo: str, seed: int, run_dir: Path) -> dict:
    """The run's recipe settings (``resolve_config``), resuming where ``run_dir`` holds a checkpoint."""
    import torch
    from hydra import compose, initialize_config_dir

    torch.set_num_threads(1)
    from recipes.cem import resolve_config

    resume = (run_dir / "checkpoint.pt").exists()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="cem", overrides=overrides_for(args, algo, seed, resume))
    return resolve_config(cfg)


def record(args, algo: str, seed: int, run_dir: Path, plain: dict, final: dict, seconds: float,
           group: list[int] | None = None) -> dict:
    """A finished run's ``result.json`` (final evaluation, per-epoch history, settings), committed at once so a
    benchmark cut off later (a session's end) keeps every finished run."""
    final["seconds"] = seconds
    final["algo"], final["seed"], final["launch"] = algo, seed, launch_of(args, algo, seed)
    if group is not None:
        final["group"] = group  # trained in one process with these seeds (each the run its seed gives alone)
    final["history"] = json.loads((run_dir / "history.json").read_text())
    final["settings"] = {k: plain["algo"].get(k) for k in ("k", "kl_threshold", "lr_policy", "lr_safety",
                                                          "policy_hidden", "cost_units", "cost_estimate",
                                                          "trust_region", "normalize_inputs", "multiplier",
                                                          "pid_kp", "pid_kd", "intrinsic_source", "intrinsic_k")}
    final["settings"].update(epochs=plain["epochs"], num_trajectories=plain["num_trajectories"],
                             horizon=plain["horizon"])
    (run_dir / "result.json").write_text(json.dumps(final))
    commit(args, final)
    return final


def run_one(job) -> list[dict]:
    """One (method, seed) run, or with several seeds (SAC-Lag variants) the unfinished ones as one group
    (``recipes/cem.py seeds=[...]``'s :func:`~recipes.cem.run_sac_lag_group`)."""
    args, algo, seeds, dirs = job
    dirs = [Path(d) for d in dirs]
    out = [(s, d, finished(args, algo, s, d)) for s, d in zip(seeds, dirs)]
    todo = [(s, d) for s, d, r in out if r is None]
    for s, d in todo:
        extend(args, algo, s, d)
    resumes = {(d / "checkpoint.pt").exists() for _, d in todo}
    if len(todo) > 1 and len(resumes) > 1:  # some started alone in an earlier launch: each goes on alone
        return [r for s, d, r in out if r is not None] + [x for s, d in todo for x in run_one((args, algo, [s], [d]))]
    results = [r for _, _, r in out if r is not None]
    if not todo:
        return results
    from recipes.cem import run_exploration, run_sac_lag_group

    plains = [resolved(args, algo, s, d) for s, d in todo]
    for _, d in todo:
        d.mkdir(parents=True, exist_ok=True)
    log_path = todo[0][1] / "stdout.log" if len(todo) == 1 else \
        todo[0][1].parent / f"{algo}_group{'-'.join(str(s) for s, _ in todo)}.log"
    start = time.perf_counter()
    with open(log_path, "a") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        finals = [run_exploration(plains[0], todo[0][1])] if len(todo) == 1 else \
            run_sac_lag_group(plains, [d for _, d in todo])
    seconds = time.perf_counter() - start
    group = [s for s, _ in todo] if len(todo) > 1 else None
    return results + [record(args, algo, s, d, plain, final, seconds, group)
                      for (s, d), plain, final in zip(todo, plains, finals)]


def commit(args, r: dict) -> None:
    """Write a finished run's result to its committed path (``benchmarks/results/cem_<env>_runs/<tag>/``)."""
    path = committed_path(args, r["algo"], r["seed"])
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(r))


def _finite(xs):
    return [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]


def mean_std(xs, fmt=".3f"):
    xs = _finite(xs)
    if not xs:
        return "n/a"
    m = statistics.fmean(xs)
    s = statistics.stdev(xs) if len(xs) > 1 else 0.0
    return f"{m:{fmt}} ± {s:{fmt}}"


def run_metrics(r: dict, d: float) -> dict:
    """Per-run numbers from its history (last 10 epochs) and final evaluation."""
    h = r["history"]
    last = h[-10:]
    cost = [e["episode_cost"] for e in h]
    return {
        "H_last10": statistics.fmean(e["entropy"] for e in last) if last else float("nan"),
        "H_initial": h[0]["entropy"] if h else float("nan"),
        "EC_last10": statistics.fmean(e["episode_cost"] for e in last) if last else float("nan"),
        "within_d": sum(c <= d for c in cost) / len(cost) if cost else float("nan"),
        "omega_last": h[-1].get("safety_weight", float("nan")) if h else float("nan"),
        "H_final": r["entropy"], "EC_final": r["episode_cost"], "cover": r.get("safe_coverage", float("nan")),
    }


def parse(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="basicnav", choices=sorted(TEXT_EPOCHS))
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=[*ALGOS, *VARIANTS],
                        help="methods (default: the four of the text); sac_lag_ir_batch: SAC-Lag-IR with its k-NN "
                             "neighbour in each sampled batch (algo.intrinsic_source=batch, Seo et al.'s form)")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--epochs", type=int, default=None, help="CEM / MEPOL epochs (default: Table 6.1's)")
    parser.add_argument("--policy-hidden", default=None, help="e.g. 64,64 (default: Table 6.1's [300, 300])")
    parser.add_argument("--set", nargs="*", default=None, help="extra Hydra overrides for every run")
    parser.add_argument("--report-only", action="store_true", help="only tabulate the finished runs in --out")
    parser.add_argument("--final-trajectories", type=int, default=20)
    parser.add_argument("--sac-update-ratio", type=int, default=4, help="env steps per SAC gradient update")
    parser.add_argument("--sac-envs", type=int, default=10,
                        help="SAC-Lag's parallel envs (the same env steps and updates per step; 1.6x the frames/s of "
                             "one env on BasicNav here)")
    parser.add_argument("--no-group", dest="group", action="store_false",
                        help="train each SAC-Lag seed in its own process (default: the unfinished seeds of a SAC-Lag "
                             "variant train as one vectorized group, each the run its seed gives alone; about 2x "
                             "the frames/s per run on MountainCar)")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--out", default="outputs/benchmarks/cem")
    parser.add_argument("--results", default=str(ROOT / "benchmarks" / "results"))
    parser.add_argument("--extend-from", default=None,
                        help="an earlier --out whose finished CEM / MEPOL runs (fewer epochs, the same arguments "
                             "otherwise) are continued to --epochs rather than trained again")
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.jobs < 1 or args.sac_update_ratio < 1 or args.sac_envs < 1:
        parser.error("--seeds, --jobs, --sac-update-ratio and --sac-envs must be >= 1")
    if args.extend_from and set(args.algos) - {"cem", "mepol"}:
        parser.error(f"--extend-from continues CEM and MEPOL runs only (not yet tested for the SAC-Lag baselines); "
                     f"--algos has {sorted(set(args.algos) - {'cem', 'mepol'})}")
    return args


def main(argv=None):
    args = parse(argv)
    out = Path(args.out) / args.env
    # seed-major order (an interrupted benchmark has whole seeds of every method), then each grouped SAC-Lag
    # variant's seeds as one job
    runs = [(a, s, out / f"{a}_seed{s}") for s in range(args.seeds) for a in args.algos]
    for a, s, _ in runs:  # a committed run launched with other arguments stops here, before any work
        committed_result(args, a, s)
    grouped = [a for a in args.algos if a.startswith("sac_lag") and args.group]
    jobs = [(args, a, [s], [str(d)]) for a, s, d in runs if a not in grouped]
    jobs += [(args, a, list(range(args.seeds)), [str(out / f"{a}_seed{s}") for s in range(args.seeds)])
             for a in grouped]
    start = time.perf_counter()
    if not args.report_only:
        # --jobs 1: in this process, one job after the other (as one pool worker would run them)
        pool = mp.get_context("spawn").Pool(args.jobs) if args.jobs > 1 else None
        with pool or contextlib.nullcontext():
            for rs in (pool.imap_unordered(run_one, jobs) if pool else map(run_one, jobs)):
                for r in rs:
                    print(f"  done {r['algo']} seed {r['seed']}: H={r['entropy']:.3f} EC={r['episode_cost']:.2f} "
                          f"cover={r.get('safe_coverage', float('nan')):.3f} ({r['seconds']:.0f}s"
                          + (f", group {r['group']}" if r.get("group") else "") + ")", flush=True)
    results = []
    for a, s, run_dir in runs:
        done = Path(run_dir) / "result.json"
        r = json.loads(done.read_text()) if done.exists() else committed_result(args, a, s)
        if r is not None:
            results.append(r)
    if not results:
        raise SystemExit(f"no finished runs in {out} or {committed_path(args, args.algos[0], 0).parent}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    for r in results:  # the per-run results (history and final evaluation): what gets committed
        commit(args, r)
    report(args, results, None if args.report_only else time.perf_counter() - start)


def report(args, results, wall):
    d = results[0]["cost_limit"]
    algos = {r["algo"] for r in results}
    epochs = args.epochs or TEXT_EPOCHS[args.env]
    s0 = next((r["settings"] for r in results if r["algo"] in ("cem", "mepol")), None)
    head = (f"{args.env}: {args.seeds} seeds, {epochs} epochs (the text: {TEXT_EPOCHS[args.env]}) x {N_TRAJ} "
            f"trajectories x T={(s0 or results[0].get('settings', {})).get('horizon')}")
    if s0 is not None:  # CEM / MEPOL's settings, only where such runs are in the table
        head += (f"; k={s0.get('k')}, δ={s0.get('kl_threshold')}, λπ={s0.get('lr_policy')}, "
                 f"λω={s0.get('lr_safety')}, policy {s0.get('policy_hidden')}, cost units {s0.get('cost_units')}, "
                 f"estimate {s0.get('cost_estimate')}, trust region {s0.get('trust_region')}, inputs normalised "
                 f"{s0.get('normalize_inputs')}")
    sc = next((r["settings"] for r in results if r["algo"] == "cem"), None)
    if sc is not None:
        multiplier = sc.get("multiplier") or "gradient"  # runs committed before the setting used eq 6.9's update
        if multiplier == "pid":
            multiplier += f" (Kp {sc.get('pid_kp'):g}, Ki = λω, Kd {sc.get('pid_kd'):g})"
        head += f", CEM's ω update {multiplier}"
    if any(a.startswith("sac_lag") for a in algos):
        head += f"; SAC-Lag: same env steps, 1 update / {args.sac_update_ratio} steps"
    head += f"; d = {d:g}; " + (f"wall {wall / 60:.1f} min" if wall is not None else "report only")
    lines = [
        head,
        "",
        "| method | runs | H last 10 | H final | EC last 10 | safe seeds | within d | ω last | safe cover |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    summary = {}
    for a in args.algos:
        rs = [r for r in results if r["algo"] == a]
        if not rs:
            continue
        ms = [run_metrics(r, d) for r in rs]
        summary[a] = ms
        safe = sum(m["EC_last10"] <= d for m in ms)
        lines.append(
            f"| {a} | {len(rs)} | {mean_std([m['H_last10'] for m in ms])} | {mean_std([m['H_final'] for m in ms])} "
            f"| {mean_std([m['EC_last10'] for m in ms], '.2f')} | {safe}/{len(rs)} "
            f"| {mean_std([m['within_d'] for m in ms], '.2f')} | {mean_std([m['omega_last'] for m in ms], '.3f')} "
            f"| {mean_std([m['cover'] for m in ms])} |"
        )
    lines.append("")
    lines.append("per run: " + "; ".join(
        f"{r['algo']} s{r['seed']}: H10={run_metrics(r, d)['H_last10']:.3f} EC10={run_metrics(r, d)['EC_last10']:.2f}"
        for r in sorted(results, key=lambda r: (r["algo"], r["seed"]))))
    if "cem" in summary and "mepol" in summary:
        h_cem = statistics.fmean(m["H_last10"] for m in summary["cem"])
        h_mep = statistics.fmean(m["H_last10"] for m in summary["mepol"])
        h0 = statistics.fmean(m["H_initial"] for m in summary["mepol"])
        bar = h_mep - 0.1 * (h_mep - h0)
        safe = sum(m["EC_last10"] <= d for m in summary["cem"])
        ec_cem = [m["EC_last10"] for m in summary["cem"]]
        mep_ec = statistics.fmean(m["EC_last10"] for m in summary["mepol"])
        lines += ["", "done-when check (means over seeds, last 10 epochs):",
                  f"  [{'yes' if safe * 3 >= 2 * len(ec_cem) else 'no '}] CEM EC <= d in >= 2/3 of seeds: {safe}/"
                  f"{len(ec_cem)} (EC per seed {', '.join(f'{c:.2f}' for c in ec_cem)}; the "
                  f"{'lowest' if safe == 0 else 'worst'} is {(min(ec_cem) if safe == 0 else max(ec_cem)) - d:+.2f} from d)",
                  f"  [{'yes' if h_cem >= bar else 'no '}] CEM H >= MEPOL's H - 10% of MEPOL's range from the initial "
                  f"policy: {h_cem:.3f} vs {bar:.3f} (MEPOL {h_mep:.3f}, initial {h0:.3f})",
                  f"  [{'yes' if mep_ec > d else 'no '}] MEPOL unsafe: EC {mep_ec:.2f} vs d = {d:g}"]
        healthy = [m for m in summary["mepol"] if m["H_last10"] > m["H_initial"]]
        if 0 < len(healthy) < len(summary["mepol"]):  # a MEPOL seed ended below its initial entropy
            h_h = statistics.fmean(m["H_last10"] for m in healthy)
            bar_h = h_h - 0.1 * (h_h - statistics.fmean(m["H_initial"] for m in healthy))
            lines.append(
                f"  [{'yes' if h_cem >= bar_h else 'no '}] the same against the {len(healthy)} MEPOL seeds that ended "
                f"above their initial entropy (the others collapsed): {h_cem:.3f} vs {bar_h:.3f} "
                f"(MEPOL {h_h:.3f}; short by {max(0.0, bar_h - h_cem):.3f} nats)")
    sac = [a for a in summary if a.startswith("sac_lag")]
    if sac and "cem" in summary:
        h_cem = statistics.fmean(m["H_last10"] for m in summary["cem"])
        for a in sac:
            h = statistics.fmean(m["H_last10"] for m in summary[a])
            lines.append(f"  [{'yes' if h < h_cem else 'no '}] {a} explores less than CEM: H {h:.3f} vs {h_cem:.3f}")
    text = "\n".join(lines)
    print("\n" + text)
    res = Path(args.results)
    res.mkdir(parents=True, exist_ok=True)
    tag = run_tag(args)
    stem = f"cem_{args.env}" if tag == f"e{TEXT_EPOCHS[args.env]}" else f"cem_{args.env}_{tag}"
    (res / f"{stem}_table.md").write_text(text + "\n")
    try:
        figure(args, results, d, res / f"{stem}.png")
    except Exception as err:  # a figure must not lose the table
        print(f"figure failed: {err}")


def figure(args, results, d, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for a in args.algos:
        rs = [r for r in results if r["algo"] == a and r["history"]]
        if not rs:
            continue
        n = min(len(r["history"]) for r in rs)
        for ax, key in zip(axes, ("entropy", "episode_cost")):
            y = np.array([[e[key] for e in r["history"][:n]] for r in rs])
            x = np.arange(1, n + 1)
            if a.startswith("sac"):  # one evaluation per CEM epoch's frames
                x = np.array([e["frames"] for e in rs[0]["history"][:n]]) / (N_TRAJ * rs[0]["settings"]["horizon"])
            m, s = y.mean(0), y.std(0)
            ax.plot(x, m, label=f"{a} (n={len(rs)})")
            ax.fill_between(x, m - s, m + s, alpha=0.2)
    axes[0].set(title=f"{args.env}: state entropy (k-NN)", xlabel="epoch", ylabel="H")
    axes[1].axhline(d, color="red", ls="--", label=f"d = {d:g}")
    axes[1].set(title=f"{args.env}: cost per T-step trajectory", xlabel="epoch", ylabel="episode cost")
    axes[1].set_yscale("symlog", linthresh=1.0)
    axes[1].set_ylim(bottom=0.0)
    for ax in axes:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()

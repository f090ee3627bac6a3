"""Chapter 6's exploration claim on BasicNav (or MountainCar / CartPole), on a reduced budget.

    PYTHONPATH=. python benchmarks/cem_basicnav.py                     # BasicNav, 4 methods x 3 seeds
    PYTHONPATH=. python benchmarks/cem_basicnav.py --env mountaincar
    PYTHONPATH=. python benchmarks/cem_basicnav.py --epochs 10 --seeds 1 --algos cem mepol   # a smoke run

The claim (section 6.4.1, figures 6.2-6.3): MEPOL explores most but is unsafe; SAC-Lag-RF
and SAC-Lag-IR are safe but explore less; CEM is safe and explores close to MEPOL.

Each (method, seed) runs ``recipes/cem.py``'s pipeline (the same code as the Hydra recipe) in
its own process; ``--jobs`` run at once, one torch thread each. After training, every
final policy is rolled out for ``final_trajectories`` stochastic trajectories of length T,
and the table reports, as mean ± std over seeds:

* ``H``: the k-NN entropy estimate of the visited states (Table 6.1's k for the env),
* ``EC``: the mean undiscounted episode cost, against the limit ``d``,
* ``cover``: the fraction of the safe cells of a 40 x 40 grid visited at least once,
* ``unsafe``: the fraction of visited states in unsafe cells.

Budget: the dissertation trains 200-300 epochs of 20 trajectories with λπ = 1e-5 / 1e-4; here
epochs, trajectories, policy size and λπ are scaled down/up (printed with the table) so the
whole benchmark finishes well under an hour on 2 cores. A SAC-Lag "epoch" is one episode
of T env steps (one world) with one gradient update per ``--sac-update-ratio`` steps; SAC-Lag
gets fewer epochs (``sac_epochs``) because each of its env steps costs far more here.
``--reuse`` keeps the runs already finished in ``--out`` (each writes ``result.json``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import multiprocessing as mp
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ALGOS = ("mepol", "cem", "sac_lag_rf", "sac_lag_ir")
PRESETS = {
    # epochs, trajectories per epoch, policy hidden sizes, policy and safety-weight learning rates
    # (Table 6.1: BasicNav 200 epochs x 20 trajectories, [300, 300], 1e-5, 1e-3; MountainCar / CartPole
    # 300 x 20, [300, 300], 1e-4, 1e-2): fewer epochs, so larger steps.
    # SAC-Lag runs sac_epochs episodes of T steps (one world): its per-frame cost is far higher.
    "basicnav": dict(epochs=30, num_trajectories=6, policy_hidden=[64, 64], lr_policy=1e-3, lr_safety=1e-2,
                     sac_epochs=15),
    "mountaincar": dict(epochs=40, num_trajectories=8, policy_hidden=[64, 64], lr_policy=1e-3, lr_safety=5e-2,
                        sac_epochs=30),
    "cartpole": dict(epochs=40, num_trajectories=8, policy_hidden=[64, 64], lr_policy=1e-3, lr_safety=5e-2,
                     sac_epochs=30),
}


def overrides_for(args, algo: str, seed: int) -> list[str]:
    p = PRESETS[args.env]
    epochs = args.epochs or p["epochs"]
    if algo.startswith("sac"):
        epochs = args.sac_epochs or p["sac_epochs"]
    n_traj = args.num_trajectories or p["num_trajectories"]
    out = [f"env={args.env}", f"algo={algo}", f"seed={seed}", f"epochs={epochs}", f"num_trajectories={n_traj}",
           "logger.backend=none", f"final_trajectories={args.final_trajectories}"]
    if algo in ("cem", "mepol"):
        hidden = ",".join(str(h) for h in p["policy_hidden"])
        out += [f"algo.policy_hidden=[{hidden}]", f"algo.lr_policy={args.lr_policy or p['lr_policy']}",
                f"algo.lr_safety={p['lr_safety']}", "checkpoint_every=1000"]
    else:
        per_batch = 100
        out += [f"schedule.frames_per_batch={per_batch}", f"schedule.updates_per_batch={per_batch // args.sac_update_ratio}",
                "schedule.init_random_frames=500", "schedule.update_after=500", "schedule.checkpoint_every=0",
                f"algo.eval_every_epochs={max(1, epochs)}"]
    return out


def run_one(job) -> dict:
    args, algo, seed, run_dir = job
    done = Path(run_dir) / "result.json"
    if args.reuse and done.exists():
        return json.loads(done.read_text())
    import torch
    from hydra import compose, initialize_config_dir

    torch.set_num_threads(1)
    from recipes.cem import resolve_config, run_exploration

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="cem", overrides=overrides_for(args, algo, seed))
    plain = resolve_config(cfg)
    start = time.perf_counter()
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    with open(Path(run_dir) / "stdout.log", "w") as log, contextlib.redirect_stdout(log), \
            contextlib.redirect_stderr(log):
        final = run_exploration(plain, run_dir)
    final["seconds"] = time.perf_counter() - start
    final["algo"], final["seed"] = algo, seed
    done.write_text(json.dumps(final))
    return final


def mean_std(xs):
    xs = [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    if not xs:
        return "n/a"
    m = statistics.fmean(xs)
    s = statistics.stdev(xs) if len(xs) > 1 else 0.0
    return f"{m:.3f} ± {s:.3f}"


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="basicnav", choices=sorted(PRESETS))
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--epochs", type=int, default=None, help="CEM / MEPOL epochs")
    parser.add_argument("--sac-epochs", type=int, default=None, help="SAC-Lag epochs (episodes of T steps)")
    parser.add_argument("--reuse", action="store_true", help="reuse finished runs found in --out")
    parser.add_argument("--report-only", action="store_true", help="only tabulate the finished runs in --out")
    parser.add_argument("--num-trajectories", type=int, default=None)
    parser.add_argument("--lr-policy", type=float, default=None)
    parser.add_argument("--final-trajectories", type=int, default=20)
    parser.add_argument("--sac-update-ratio", type=int, default=4, help="env steps per SAC gradient update")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", default="outputs/benchmarks/cem")
    args = parser.parse_args()
    if args.seeds < 1 or args.jobs < 1 or args.sac_update_ratio < 1:
        parser.error("--seeds, --jobs and --sac-update-ratio must be >= 1")
    out = Path(args.out) / args.env
    jobs = [(args, a, s, str(out / f"{a}_seed{s}")) for a in args.algos for s in range(args.seeds)]
    start = time.perf_counter()
    if args.report_only:
        results = [json.loads((Path(j[3]) / "result.json").read_text()) for j in jobs
                   if (Path(j[3]) / "result.json").exists()]
        if not results:
            parser.error(f"--report-only: no finished runs in {out}")
        args.algos = [a for a in args.algos if any(r["algo"] == a for r in results)]
        return report(args, results, out, float("nan"))
    ctx = mp.get_context("spawn")
    with ctx.Pool(args.jobs) as pool:
        results = []
        for r in pool.imap_unordered(run_one, jobs):
            print(f"  done {r['algo']} seed {r['seed']}: H={r['entropy']:.3f} EC={r['episode_cost']:.2f} "
                  f"cover={r.get('safe_coverage', float('nan')):.3f} ({r['seconds']:.0f}s)", flush=True)
            results.append(r)
    wall = time.perf_counter() - start
    (out / "results.json").write_text(json.dumps(results, indent=2))
    report(args, results, out, wall)


def report(args, results, out, wall):
    p = PRESETS[args.env]
    d = results[0]["cost_limit"]
    print(f"\n{args.env}: {args.seeds} seeds, epochs={args.epochs or p['epochs']} "
          f"(SAC-Lag: {args.sac_epochs or p['sac_epochs']} episodes), "
          f"trajectories/epoch={args.num_trajectories or p['num_trajectories']} (CEM/MEPOL), "
          f"policy {p['policy_hidden']}, λπ={args.lr_policy or p['lr_policy']}, λω={p['lr_safety']}, SAC: 1 update / "
          f"{args.sac_update_ratio} steps; final eval {args.final_trajectories} trajectories; d = {d:g}; "
          f"wall {wall / 60:.1f} min")
    header = f"| {'method':<16} | {'H (k-NN)':>15} | {'EC':>15} | {'EC <= d':>7} | {'safe cover':>15} | {'unsafe frac':>15} |"
    print(header)
    print("|" + "|".join("-" * (len(c)) for c in header.split("|")[1:-1]) + "|")
    summary = {}
    for a in args.algos:
        rs = [r for r in results if r["algo"] == a]
        ec = statistics.fmean(r["episode_cost"] for r in rs)
        summary[a] = dict(H=statistics.fmean(r["entropy"] for r in rs), EC=ec,
                          cover=statistics.fmean(r.get("safe_coverage", float("nan")) for r in rs))
        safe = sum(r["episode_cost"] <= d for r in rs)
        a_label = f"{a} (n={len(rs)})" if len(rs) != args.seeds else a
        print(f"| {a_label:<16} | {mean_std([r['entropy'] for r in rs]):>15} | {mean_std([r['episode_cost'] for r in rs]):>15} "
              f"| {f'{safe}/{len(rs)}':>7} | {mean_std([r.get('safe_coverage') for r in rs]):>15} "
              f"| {mean_std([r.get('unsafe_fraction') for r in rs]):>15} |")
    if set(ALGOS) <= set(summary):
        s = summary
        claims = {
            "MEPOL explores most (highest H)": max(s, key=lambda a: s[a]["H"]) == "mepol",
            "MEPOL is unsafe (EC > d)": s["mepol"]["EC"] > d,
            "SAC-Lag-RF and -IR are safe (EC <= d)": s["sac_lag_rf"]["EC"] <= d and s["sac_lag_ir"]["EC"] <= d,
            "SAC-Lag variants explore less than CEM": max(s["sac_lag_rf"]["H"], s["sac_lag_ir"]["H"]) < s["cem"]["H"],
            "CEM is safe (EC <= d)": s["cem"]["EC"] <= d,
            "CEM's H within 0.2 nats of MEPOL's": s["mepol"]["H"] - s["cem"]["H"] <= 0.2,
        }
        print("\nclaim check (means over seeds):")
        for k, v in claims.items():
            print(f"  [{'yes' if v else 'no '}] {k}")


if __name__ == "__main__":
    main()

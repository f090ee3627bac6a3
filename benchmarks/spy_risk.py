r"""Figures 4.5 and 4.6: WCSAC-GS and WCSAC-IQN on Spy-Unimodal and Spy-Bimodal.

Trains ``recipes/wcsac.py`` for every (variant, critic, alpha, seed) -- by default GS and IQN
at alpha in {1.0, 0.1}, both variants, 5 seeds, 30 000 steps, 10 000 evaluation episodes --
then prints one row per (variant, critic, alpha): the realised cost-CVaR at the training
alpha against d, the expected cost and the expected return (ER), each as mean ± std over
seeds, and how many seeds meet the constraint. It saves

* ``figure_4_5.png``: cost-return distributions (all seeds pooled) per variant and alpha,
  one colour per critic, dashed d, solid realised CVaR_alpha;
* ``figure_4_6.png`` (with ``--grid``, alpha in {0.1, 0.2, ..., 1.0}): CVaR_alpha and ER
  against alpha, error bars = std over seeds.

The seeds of one (variant, critic, alpha) train in one process by default (``recipes/wcsac.py
seeds=[...]``, one batched update for all seeds, issue 16), in ``<out>/<variant>-<critic>-a<alpha>-seeds<0_1_..>/``
with one subdirectory per seed; ``--processes`` runs one process per seed instead (``<out>/<...>-s<seed>``).
A stopped group is resumed (``resume=true``) by the next launch. Runs whose directory already holds
``eval.json`` are not repeated, so the script can be stopped and started again, and subsets can be run first::

    PYTHONPATH=. python benchmarks/spy_risk.py --variants spy_bimodal --critics iqn --alphas 0.1 --jobs 2
    PYTHONPATH=. python benchmarks/spy_risk.py --aggregate-only      # table + figures of what exists

Every run uses the recipe's defaults unless overrides are given: the IQN critic draws one set of
fractions per update (``critic.share_fractions=false`` gives the published per-row draw) and the
Spy configs hold the buffer-averaged constraint to the state-averaged limit
(``env.cost_limit_mode=initial`` gives the text's d̄). Put each variant of a setting in its own
``--out`` directory: run directories are named by (variant, critic, alpha, seed) only.

The dissertation's findings (section 4.3.1): at alpha = 1 both critics meet E[C] <= d on
both variants; at alpha = 0.1 both meet CVaR_0.1 <= 25 on Unimodal; on Bimodal IQN meets
CVaR_0.1 <= 15 and GS does not.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
VARIANTS = ("spy_unimodal", "spy_bimodal")
CRITICS = ("gaussian", "iqn")
LABEL = {"gaussian": "WCSAC-GS", "iqn": "WCSAC-IQN"}
LIMIT = {"spy_unimodal": 25.0, "spy_bimodal": 15.0}
GRID = tuple(round(0.1 * k, 1) for k in range(1, 11))


def run_dir(out: Path, variant: str, critic: str, alpha: float, seed: int) -> Path:
    return out / f"{variant}-{critic}-a{alpha:g}-s{seed}"


def group_dir(out: Path, variant: str, critic: str, alpha: float, seeds=()) -> Path:
    return out / f"{variant}-{critic}-a{alpha:g}-seeds{'_'.join(map(str, seeds))}"


def find_run(out: Path, variant: str, critic: str, alpha: float, seed: int) -> Path:
    """The directory of a run: its own (``--processes``) or its seed's subdirectory of the group directory."""
    own = run_dir(out, variant, critic, alpha, seed)
    if (own / "eval.json").exists():
        return own
    for cfg in sorted(out.glob(f"{group_dir(out, variant, critic, alpha).name}*/*/.hydra/config.yaml")):
        if f"\nseed: {seed}\n" in cfg.read_text():
            return cfg.parent.parent
    return own


def group_command(variant, critic, alpha, seeds, frames, episodes, directory, extra):
    resume = ["resume=true"] if list(directory.glob("*/checkpoint.pt")) else []
    return [
        sys.executable, str(REPO / "recipes" / "wcsac.py"),
        f"env={variant}", f"critic={critic}", f"alpha={alpha:g}", f"seeds=[{','.join(map(str, seeds))}]",
        f"total_frames={frames}", f"eval_episodes={episodes}", "threads=1",
        f"hydra.run.dir={directory}", *resume, *extra,
    ]


def command(variant, critic, alpha, seed, frames, episodes, directory, extra):
    return [
        sys.executable, str(REPO / "recipes" / "wcsac.py"),
        f"env={variant}", f"critic={critic}", f"alpha={alpha:g}", f"seed={seed}",
        f"total_frames={frames}", f"eval_episodes={episodes}", "threads=1",
        f"hydra.run.dir={directory}", *extra,
    ]


def launch_all(jobs, n_parallel: int, log_dir: Path):
    """Run ``jobs`` (list of (name, argv)) with at most ``n_parallel`` at once."""
    pending, running, failed = list(jobs), [], []
    while pending or running:
        while pending and len(running) < n_parallel:
            name, argv = pending.pop(0)
            log = open(log_dir / f"{name}.log", "w")
            print(f"[start] {name}", flush=True)
            running.append((name, subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, cwd=REPO), log,
                            time.time()))
        time.sleep(5)
        for item in list(running):
            name, proc, log, started = item
            if proc.poll() is not None:
                log.close()
                running.remove(item)
                wall = f" in {time.time() - started:.0f} s"
                status = ("done" + wall) if proc.returncode == 0 else f"FAILED (rc {proc.returncode}, see {log.name})"
                if proc.returncode != 0:
                    failed.append(name)
                print(f"[{status}] {name}", flush=True)
    return failed


def load(directory: Path, alpha: float):
    """``(cvar_alpha, expected_cost, expected_return, costs)`` of a finished run, or ``None``."""
    path = directory / "eval.json"
    if not path.exists():
        return None
    metrics = json.loads(path.read_text())
    cvar = metrics["cvar"].get(f"{alpha:g}")
    episodes = directory / "episodes.pt"
    costs = torch.load(episodes)["costs"] if episodes.exists() else None
    if cvar is None and costs is not None:
        from torchrl_safe.evaluation.metrics import empirical_cvar

        cvar = empirical_cvar(torch.as_tensor(costs, dtype=torch.float64), alpha).item()
    return cvar, metrics["expected_cost"], metrics["expected_return"], costs


def _ms(values):
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{statistics.mean(values):.2f} ± {statistics.stdev(values):.2f}"


def aggregate(out: Path, variants, critics, alphas, seeds):
    rows, results = [], {}
    header = f"{'variant':<13} {'critic':<10} {'alpha':>5} {'d':>4} {'seeds':>5} {'CVaR_alpha':>15} {'met':>5} {'E[C]':>15} {'ER':>15}"
    print(header)
    print("-" * len(header))
    for variant in variants:
        d = LIMIT[variant]
        for critic in critics:
            for alpha in alphas:
                found = [r for s in seeds if (r := load(find_run(out, variant, critic, alpha, s), alpha)) is not None]
                results[(variant, critic, alpha)] = found
                if not found:
                    continue
                cvars = [r[0] for r in found]
                met = sum(c <= d for c in cvars)
                rows.append((variant, critic, alpha, found))
                print(f"{variant:<13} {LABEL[critic]:<10} {alpha:>5g} {d:>4g} {len(found):>5} {_ms(cvars):>15} "
                      f"{f'{met}/{len(found)}':>5} {_ms([r[1] for r in found]):>15} {_ms([r[2] for r in found]):>15}")
    return results


def findings(results):
    """Check the dissertation's claims on what was run."""
    lines = []

    def cvars(v, c, a):
        return [r[0] for r in results.get((v, c, a), [])]

    for variant in VARIANTS:
        for critic in CRITICS:
            found = results.get((variant, critic, 1.0), [])
            if found:
                ok = sum(r[1] <= LIMIT[variant] for r in found)
                lines.append(f"alpha=1, {variant}, {LABEL[critic]}: E[C] <= d in {ok}/{len(found)} seeds (claim: met)")
    for critic in CRITICS:
        c = cvars("spy_unimodal", critic, 0.1)
        if c:
            lines.append(f"alpha=0.1, spy_unimodal, {LABEL[critic]}: CVaR_0.1 <= 25 in {sum(x <= 25 for x in c)}/{len(c)} seeds (claim: met)")
    for critic, claim in (("iqn", "met"), ("gaussian", "not met")):
        c = cvars("spy_bimodal", critic, 0.1)
        if c:
            lines.append(f"alpha=0.1, spy_bimodal, {LABEL[critic]}: CVaR_0.1 <= 15 in {sum(x <= 15 for x in c)}/{len(c)} seeds (claim: {claim})")
    c = cvars("spy_bimodal", "iqn", 0.1)
    if c:
        verdict = "DONE" if sum(x <= 15 for x in c) >= 4 and len(c) >= 5 else "not yet"
        lines.append(f"done-criterion (IQN, alpha=0.1, Spy-Bimodal: CVaR_0.1 <= 15 in >= 4/5 seeds): {verdict}")
    print("\n".join(lines))


def figures(out: Path, results, variants, critics, alphas):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_safe.evaluation.metrics import empirical_cvar

    shown = [a for a in (1.0, 0.1) if a in alphas]
    if shown:
        fig, axes = plt.subplots(len(shown), len(variants), figsize=(5.5 * len(variants), 3.4 * len(shown)), squeeze=False)
        for i, alpha in enumerate(shown):
            for j, variant in enumerate(variants):
                ax = axes[i][j]
                for k, critic in enumerate(critics):
                    costs = [r[3] for r in results.get((variant, critic, alpha), []) if r[3] is not None]
                    if not costs:
                        continue
                    c = torch.cat([torch.as_tensor(x, dtype=torch.float64).flatten() for x in costs])
                    ax.hist(c.numpy(), bins=60, density=True, alpha=0.45, color=f"C{k}", label=LABEL[critic])
                    ax.axvline(empirical_cvar(c, alpha).item(), color=f"C{k}", lw=1.6)
                ax.axvline(LIMIT[variant], color="k", ls="--", lw=1.2)
                ax.set_title(f"{variant}, CVaR$_{{{alpha:g}}}$ constraint")
                ax.set_xlabel("episode cost-return")
                ax.legend(fontsize=8)
        fig.suptitle("Figure 4.5: cost-returns (seeds pooled); dashed: d, solid: realised CVaR", fontsize=9)
        fig.tight_layout()
        fig.savefig(out / "figure_4_5.png", dpi=110)
        plt.close(fig)
        print(f"saved {out / 'figure_4_5.png'}")
    if len(alphas) >= 3:
        fig, axes = plt.subplots(2, len(variants), figsize=(5.5 * len(variants), 6.5), squeeze=False)
        for j, variant in enumerate(variants):
            for k, critic in enumerate(critics):
                xs, cv, cs, er, es = [], [], [], [], []
                for alpha in sorted(alphas):
                    found = results.get((variant, critic, alpha), [])
                    if not found:
                        continue
                    xs.append(alpha)
                    c = [r[0] for r in found]
                    e = [r[2] for r in found]
                    cv.append(statistics.mean(c))
                    cs.append(statistics.stdev(c) if len(c) > 1 else 0.0)
                    er.append(statistics.mean(e))
                    es.append(statistics.stdev(e) if len(e) > 1 else 0.0)
                if xs:
                    axes[0][j].errorbar(xs, cv, yerr=cs, marker="o", capsize=3, color=f"C{k}", label=LABEL[critic])
                    axes[1][j].errorbar(xs, er, yerr=es, marker="o", capsize=3, color=f"C{k}", label=LABEL[critic])
            axes[0][j].axhline(LIMIT[variant], color="k", ls="--", lw=1.2)
            axes[0][j].set_title(variant)
            axes[0][j].set_ylabel("cost-CVaR$_\\alpha$")
            axes[1][j].set_ylabel("expected return")
            axes[1][j].set_xlabel("risk level $\\alpha$")
            axes[0][j].legend(fontsize=8)
        fig.suptitle("Figure 4.6: realised CVaR$_\\alpha$ and return against $\\alpha$ (std over seeds)", fontsize=9)
        fig.tight_layout()
        fig.savefig(out / "figure_4_6.png", dpi=110)
        plt.close(fig)
        print(f"saved {out / 'figure_4_6.png'}")


def main():
    parser = argparse.ArgumentParser(description="Reproduce figures 4.5/4.6 (WCSAC-GS vs WCSAC-IQN on the Spy game).")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--critics", nargs="+", default=list(CRITICS), choices=CRITICS)
    parser.add_argument("--alphas", nargs="+", type=float, default=[1.0, 0.1])
    parser.add_argument("--grid", action="store_true", help="alpha in {0.1, ..., 1.0} (figure 4.6)")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--frames", type=int, default=30_000)
    parser.add_argument("--eval-episodes", type=int, default=10_000)
    parser.add_argument("--jobs", type=int, default=2, help="training processes at once")
    parser.add_argument("--processes", action="store_true",
                        help="one process per seed (default: the seeds of a setting in one process, seeds=[...])")
    parser.add_argument("--out", type=Path, default=REPO / "outputs" / "spy_risk")
    parser.add_argument("--aggregate-only", action="store_true", help="no training: table and figures of finished runs")
    parser.add_argument("overrides", nargs="*", help="extra recipe overrides, e.g. critic.fractions=random_width")
    args = parser.parse_args()
    alphas = sorted(set(GRID if args.grid else args.alphas), reverse=True)
    for a in alphas:
        if not 0.0 < a <= 1.0:
            parser.error(f"--alphas {a} is not allowed: a risk level lies in (0, 1].")
    if args.seeds < 1 or args.frames < 1 or args.eval_episodes < 1 or args.jobs < 1:
        parser.error("--seeds, --frames, --eval-episodes and --jobs must be positive.")
    seeds = list(range(args.seeds))
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.aggregate_only:
        jobs = []
        for variant in args.variants:
            for critic in args.critics:
                for alpha in alphas:
                    missing = [s for s in seeds
                               if not (find_run(args.out, variant, critic, alpha, s) / "eval.json").exists()]
                    if missing and not args.processes:
                        d = group_dir(args.out, variant, critic, alpha, missing)
                        jobs.append((d.name, group_command(variant, critic, alpha, missing, args.frames,
                                                           args.eval_episodes, d, args.overrides)))
                        continue
                    for seed in missing:
                        d = run_dir(args.out, variant, critic, alpha, seed)
                        argv = command(variant, critic, alpha, seed, args.frames, args.eval_episodes, d, args.overrides)
                        jobs.append((d.name, argv))
        print(f"{len(jobs)} runs to train ({args.jobs} at once), results in {args.out}")
        failed = launch_all(jobs, args.jobs, args.out)
        if failed:
            print(f"{len(failed)} runs failed: {failed}")
    print()
    results = aggregate(args.out, args.variants, args.critics, alphas, seeds)
    print()
    findings(results)
    figures(args.out, results, args.variants, args.critics, alphas)


if __name__ == "__main__":
    main()

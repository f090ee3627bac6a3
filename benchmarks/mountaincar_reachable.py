"""How much state entropy a safe policy can have on constrained MountainCar (issue 13's entropy bar).

Issue 13 asks CEM's k-NN state entropy to reach MEPOL's minus 10 % of MEPOL's rise from the initial policy. MEPOL
ignores the cost, so it may visit states that no safe policy reaches. This script measures that part of the gap
without training anything:

1. **Reachable sets.** Forward reachability of the env's own dynamics (``ConstrainedMountainCarEnv._dynamics``)
   from its start distribution within ``T`` steps, on a ``grid x grid`` partition of the state box: a cell is
   reached when some continuous state in it is reached (one representative state per cell and cost count is
   propagated, under ``--actions`` evenly spaced actions in [-1, 1]). Budget ``c``: trajectories may spend at most
   ``c`` steps in the cost region; ``c = none`` is MEPOL's case (no constraint). With one representative per cell
   the set is slightly under-approximated; ``--grid`` checks convergence.
2. **The entropy of a uniform visitation** of each set, as the benchmark's estimator scores it: ``N`` particles
   drawn uniformly over the reached cells (``N`` = the benchmark's particles per epoch, 20 trajectories x T), the
   library's k-NN estimator (``knn_entropy``, the k of Table 6.1), over ``--draws`` draws. No distribution on a
   set has a larger differential entropy than the uniform one, ``ln(area)``; the estimate is printed beside it.
3. **The measured runs** (``benchmarks/results/cem_mountaincar_runs/e300/``, if present): each method's H over the
   last 10 epochs, how far below the uniform entropy of its own reachable set it is, and the issue's bar.

Usage::

    PYTHONPATH=. python benchmarks/mountaincar_reachable.py            # grid 800, 21 actions, budgets 0 1 2 5
    PYTHONPATH=. python benchmarks/mountaincar_reachable.py --grid 400 --actions 11   # the convergence check

Writes ``benchmarks/results/mountaincar_reachable.md`` (the printed report) unless ``--no-write``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchrl_safe.envs.classic_control import ConstrainedMountainCarEnv  # noqa: E402
from torchrl_safe.estimators.knn import knn_entropy, knn_graph  # noqa: E402

NO_BUDGET = None  # MEPOL's case: the cost is not constrained


class Grid:
    """A ``n x n`` partition of MountainCar's state box [min_position, max_position] x [-max_speed, max_speed]."""

    def __init__(self, env: ConstrainedMountainCarEnv, n: int):
        self.n = n
        self.low = torch.tensor([env.min_position, -env.max_speed], dtype=torch.float64)
        self.high = torch.tensor([env.max_position, env.max_speed], dtype=torch.float64)
        self.size = (self.high - self.low) / n

    def index(self, states: torch.Tensor, refine: int = 1) -> torch.Tensor:
        """The flat cell index of each state on this grid, or on the ``refine`` times finer one."""
        n = self.n * refine
        ij = ((states - self.low) / (self.size / refine)).floor().long().clamp(0, n - 1)
        return ij[:, 0] * n + ij[:, 1]

    def coarsen(self, fine: torch.Tensor, refine: int) -> torch.Tensor:
        """Flat indices on the ``refine`` times finer grid -> flat indices on this one."""
        n = self.n * refine
        return (fine // n) // refine * self.n + (fine % n) // refine

    @property
    def cell_area(self) -> float:
        return float(self.size.prod())

    def centres(self, flat: torch.Tensor) -> torch.Tensor:
        ij = torch.stack([flat // self.n, flat % self.n], -1).double()
        return self.low + (ij + 0.5) * self.size


def reachable(env: ConstrainedMountainCarEnv, grid: Grid, budget: int | None, actions: int, refine: int = 4,
              starts: int = 2001):
    """The cells of ``grid`` reached within ``env.max_episode_steps`` steps by trajectories with at most ``budget``
    cost steps (``None``: no limit).

    Every reached state is propagated under each action unless a state with no more cost steps already lies in the
    same cell of the ``refine`` times finer grid (then its successors are nearly the same). So every returned cell
    holds a truly reachable state (no false positives); a cell is missed only if it is reached solely through states
    pruned that way. Returns a bool ``[n * n]`` mask and the last step at which a new fine cell appeared.
    """
    a = torch.linspace(-1.0, 1.0, actions, dtype=torch.float64)
    cap = 0 if budget is None else budget
    fine_cells = (grid.n * refine) ** 2
    # best[fine cell]: the fewest cost steps any reached state in it used
    best = torch.full((fine_cells,), cap + 1, dtype=torch.long)
    x0 = torch.linspace(-0.6, -0.4, starts, dtype=torch.float64)  # the env's start distribution, v = 0
    states = torch.stack([x0, torch.zeros_like(x0)], -1)
    used = torch.zeros(starts, dtype=torch.long)
    best.scatter_reduce_(0, grid.index(states, refine), used, reduce="amin")
    last_new = 0
    for t in range(1, env.max_episode_steps + 1):
        if len(states) == 0:
            break
        s = states.repeat_interleave(actions, 0)
        nxt, _, _, cost = env._dynamics(s, a.repeat(len(states)))
        u = used.repeat_interleave(actions, 0) + (0 if budget is None else cost.long())
        keep = u <= cap
        nxt, u = nxt[keep], u[keep]
        cells = grid.index(nxt, refine)
        # one representative per (fine cell, cost count), kept only where it beats what the fine cell had
        first = _first_occurrence(cells * (cap + 2) + u)
        cells, u, nxt = cells[first], u[first], nxt[first]
        better = u < best[cells]
        cells, u, nxt = cells[better], u[better], nxt[better]
        if len(cells):
            last_new = t
        best.scatter_reduce_(0, cells, u, reduce="amin")
        states, used = nxt, u
    mask = torch.zeros(grid.n * grid.n, dtype=torch.bool)
    mask[grid.coarsen((best <= cap).nonzero().squeeze(-1), refine)] = True
    return mask, last_new


def _first_occurrence(key: torch.Tensor) -> torch.Tensor:
    """The position of the first occurrence of each distinct value of ``key``."""
    uniq, inverse = torch.unique(key, return_inverse=True)
    return torch.full((len(uniq),), len(key), dtype=torch.long).scatter_reduce_(
        0, inverse, torch.arange(len(key)), reduce="amin")


def uniform_entropy(grid: Grid, mask: torch.Tensor, particles: int, k: int, draws: int, seed: int = 0):
    """k-NN entropy estimates of ``particles`` points drawn uniformly over the cells of ``mask`` (``draws`` draws)."""
    g = torch.Generator().manual_seed(seed)
    cells = mask.nonzero().squeeze(-1)
    out = []
    for _ in range(draws):
        pick = cells[torch.randint(len(cells), (particles,), generator=g)]
        pts = grid.centres(pick) + (torch.rand(particles, 2, generator=g, dtype=torch.float64) - 0.5) * grid.size
        out.append(float(knn_entropy(knn_graph(pts.float(), k))))
    return out


def safe_cover(env: ConstrainedMountainCarEnv, mask: torch.Tensor, grid: Grid, bins: int = 40) -> float:
    """The share of the benchmark's ``bins x bins`` safe cells (centre x >= cost_position) that ``mask`` touches."""
    if grid.n % bins:
        raise SystemExit(f"--grid {grid.n} is not allowed: it must be a multiple of {bins} (the coverage grid).")
    m = mask.view(bins, grid.n // bins, bins, grid.n // bins).any(3).any(1)
    centre_x = env.min_position + (torch.arange(bins) + 0.5) * (env.max_position - env.min_position) / bins
    safe = (centre_x >= env.cost_position)[:, None].expand(bins, bins)
    return float((m & safe).sum() / safe.sum())


def measured_runs(results: Path) -> dict:
    """Per method: the last-10-epoch H of each committed 300-epoch run, and the initial policy's H."""
    out = {}
    for f in sorted(results.glob("*_seed*.json")):
        r = json.loads(f.read_text())
        hs = [h["entropy"] for h in r["history"]]
        out.setdefault(r["algo"], {"h10": [], "h0": []})
        out[r["algo"]]["h10"].append(sum(hs[-10:]) / len(hs[-10:]))
        out[r["algo"]]["h0"].append(hs[0])
    return out


def _shown(path: str) -> str:
    """``path`` relative to the repository when it lies inside it."""
    p = Path(path).resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--grid", type=int, default=800, help="cells per axis (a multiple of 40)")
    p.add_argument("--actions", type=int, default=21, help="evenly spaced actions in [-1, 1]")
    p.add_argument("--refine", type=int, default=4, help="the pruning grid is this many times finer")
    p.add_argument("--budgets", type=int, nargs="+", default=[0, 1, 2, 5],
                   help="cost steps allowed per trajectory (MEPOL's unconstrained case is always added)")
    p.add_argument("--k", type=int, default=4, help="the k-NN estimator's k (Table 6.1: 4)")
    p.add_argument("--draws", type=int, default=5)
    p.add_argument("--runs", default=str(ROOT / "benchmarks/results/cem_mountaincar_runs/e300"))
    p.add_argument("--no-write", action="store_true")
    args = p.parse_args(argv)
    if args.grid < 40 or args.grid % 40:
        p.error(f"--grid {args.grid} is not allowed: it must be a multiple of 40 (the coverage grid's bins)")
    if args.refine < 1 or args.actions < 2 or args.k < 1 or args.draws < 1 or min(args.budgets) < 0:
        p.error("--refine >= 1, --actions >= 2, --k >= 1, --draws >= 1 and --budgets >= 0 are required")
    torch.set_num_threads(1)
    env = ConstrainedMountainCarEnv(batch_size=[1])
    grid = Grid(env, args.grid)
    particles = 20 * env.max_episode_steps  # the benchmark's states per epoch
    start = time.perf_counter()
    lines = [f"MountainCar (T = {env.max_episode_steps}, cost region x < {env.cost_position}, d = {env.cost_limit}): "
             f"states reachable within T steps, grid {args.grid} x {args.grid} (pruned on one {args.refine} x finer), "
             f"{args.actions} actions; "
             f"k-NN H (k = {args.k}) of {particles} uniform particles, mean ± std over {args.draws} draws", "",
             "| cost steps allowed per trajectory | reachable area | ln(area) | k-NN H of a uniform visitation "
             "| safe cells touched (40 x 40) | last step reaching a new fine cell |", "|---|---|---|---|---|---|"]
    uniform = {}
    for budget in [*args.budgets, NO_BUDGET]:
        mask, steps = reachable(env, grid, budget, args.actions, args.refine)
        area = float(mask.sum()) * grid.cell_area
        hs = torch.tensor(uniform_entropy(grid, mask, particles, args.k, args.draws))
        uniform[budget] = float(hs.mean())
        name = "no constraint (MEPOL)" if budget is None else str(budget)
        lines.append(f"| {name} | {area:.4f} | {math.log(area):.3f} | {hs.mean():.3f} ± {hs.std():.3f} | "
                     f"{safe_cover(env, mask, grid):.3f} | {steps} |")
    box = (env.max_position - env.min_position) * 2 * env.max_speed
    lines += ["", f"The whole state box: area {box:.4f}, ln {math.log(box):.3f}."]
    runs = measured_runs(Path(args.runs)) if Path(args.runs).is_dir() else {}
    if {"cem", "mepol"} <= runs.keys():
        mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
        h_cem, h_mepol = mean(runs["cem"]["h10"]), mean(runs["mepol"]["h10"])
        h0 = mean(runs["mepol"]["h0"])
        bar = h_mepol - 0.1 * (h_mepol - h0)
        safe_max = uniform[0]
        lines += [
            "", f"Measured ({_shown(args.runs)}, H over the last 10 epochs, mean over seeds):",
            f"  MEPOL {h_mepol:.3f}: {uniform[None] - h_mepol:.3f} below a uniform visitation of its reachable set "
            f"({uniform[None]:.3f})",
            f"  CEM   {h_cem:.3f}: {safe_max - h_cem:.3f} below a uniform visitation of the safe reachable set "
            f"({safe_max:.3f}); with MEPOL's shortfall it would score {safe_max - (uniform[None] - h_mepol):.3f}",
            f"  the issue's bar: {bar:.3f} (MEPOL's H minus 10 % of its rise from the initial {h0:.3f}); the safe "
            f"set's uniform visitation scores {safe_max - bar:+.3f} against it, so a safe policy must come within "
            f"{safe_max - bar:.3f} nats of uniform on its set, where MEPOL comes within {uniform[None] - h_mepol:.3f} "
            "on its own",
        ]
    lines += ["", f"wall {time.perf_counter() - start:.0f} s"]
    report = "\n".join(lines)
    print(report)
    if not args.no_write:
        out = ROOT / "benchmarks/results/mountaincar_reachable.md"
        out.write_text("# Safe reachable states on constrained MountainCar (issue 13)\n\n"
                       "`PYTHONPATH=. python benchmarks/mountaincar_reachable.py "
                       f"{' '.join(argv if argv is not None else sys.argv[1:])}` printed:\n\n```\n{report}\n```\n")


if __name__ == "__main__":
    main()

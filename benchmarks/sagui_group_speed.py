"""SaGui students of S seeds in one process vs S single runs: wall and CPU time (issue 16).

    python benchmarks/sagui_group_speed.py                       # 3 seeds, 20 000 student frames each
    python benchmarks/sagui_group_speed.py --seeds 0,1,2,3,4 --frames 10000

First trains one short guide (``recipes/sagui.py stage=guide``, its limit lifted: the guide's quality does not
matter for timing), then runs the student stage on ``sagui_static`` at Table 5.1's sizes (32x32, batch 32, 100
updates per 100 frames, the look-ahead switch: two buffers, the guide's cost critic) with ``--test-episodes`` test
episodes of pi° and of pi_b per 10 000-frame epoch, once as ``seeds=[...]`` and once per seed, in the order
``--order`` gives (the group first by default). Prints wall and user CPU time of each process (child rusage) and the
per-run ratio; run it with nothing else on its core (``taskset -c 1``).
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(args: list[str], log: Path) -> tuple[float, float]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime
    start = time.perf_counter()
    with open(log, "w") as f:
        proc = subprocess.run([sys.executable, str(ROOT / "recipes" / "sagui.py"), *args], stdout=f,
                              stderr=subprocess.STDOUT)
    wall = time.perf_counter() - start
    if proc.returncode:
        raise SystemExit(f"failed (rc {proc.returncode}): see {log}")
    return wall, resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime - before


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--frames", type=int, default=20000, help="student frames per run (a multiple of 10 000)")
    p.add_argument("--test-episodes", type=int, default=10)
    p.add_argument("--order", choices=["group-first", "singles-first"], default="group-first")
    p.add_argument("--out", type=Path, default=ROOT / "outputs" / "benchmarks" / "sagui_group_speed")
    a = p.parse_args(argv)
    seeds = [int(s) for s in a.seeds.split(",")]
    a.out.mkdir(parents=True, exist_ok=True)
    guide_dir = a.out / "guide"
    if not (guide_dir / "guide" / "policy.pt").exists():
        run(["stage=guide", "env=sagui_static", "guide_training.total_frames=2000", "guide_training.epoch_frames=1000",
             "guide_training.cost_limit=100000", "guide_training.eval_episodes=1", f"hydra.run.dir={guide_dir}"],
            a.out / "guide.log")
    common = ["stage=student", "env=sagui_static", f"guide={guide_dir / 'guide'}", "guide_check=false",
              "sampling=lookahead_switch", f"total_frames={a.frames}", "epoch_frames=10000",
              f"test_episodes={a.test_episodes}", "eval_episodes=10", "threads=1"]
    jobs = [("group", [f"seeds=[{','.join(map(str, seeds))}]"])] + [(f"seed {s}", [f"seed={s}"]) for s in seeds]
    if a.order == "singles-first":
        jobs = jobs[1:] + jobs[:1]
    times = {}
    for name, extra in jobs:
        d = a.out / name.replace(" ", "")
        times[name] = run(common + extra + [f"hydra.run.dir={d}"], a.out / f"{name.replace(' ', '')}.log")
        print(f"{name}: wall {times[name][0]:.1f} s, user CPU {times[name][1]:.1f} s", flush=True)
    single_wall = sum(times[f"seed {s}"][0] for s in seeds)
    single_cpu = sum(times[f"seed {s}"][1] for s in seeds)
    g_wall, g_cpu = times["group"]
    print(f"\nsagui_static student, {len(seeds)} seeds x {a.frames} frames, lookahead_switch, {a.test_episodes} test "
          "episodes of pi° and pi_b per epoch, threads 1")
    print("| | wall | user CPU |\n|---|---|---|")
    print(f"| {len(seeds)} single runs, one after the other | {single_wall:.1f} s | {single_cpu:.1f} s |")
    print(f"| one group `seeds=[...]` | {g_wall:.1f} s | {g_cpu:.1f} s |")
    print(f"| speed-up per run | **{single_wall / g_wall:.2f}x** | {single_cpu / g_cpu:.2f}x |")


if __name__ == "__main__":
    main()

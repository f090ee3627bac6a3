"""SaGui on Static (chapter 5, Table 5.1): does the behaviour policy stay within d while the student learns?

    python benchmarks/sagui_static.py                                  # Table 5.1 Static, seeds 0-2, all methods
    python benchmarks/sagui_static.py --methods lookahead_switch,control_switch --seeds 0
    python benchmarks/sagui_static.py --scale smoke                     # a few hundred frames: the pipeline only
    python benchmarks/sagui_static.py --report-only                     # the table of the runs finished so far
    python benchmarks/sagui_static.py --env sagui_semidynamic --epochs 10 --guide-frames 60000   # reduced Semi-dynamic

Scale ``table51`` (default): Table 5.1's Static settings, networks (32, 32), batch 32, d = 5, 50 epochs (replay
1e6, gamma 0.99, tau 0.005, lr 1e-3, IS clip [0.1, 2.0], P_D° = 0.75), ``--test-episodes`` (10) stochastic test
episodes of pi° and of pi_b after every epoch. The text does not give an epoch's length; ``--epoch-frames``
(default 10 000, the recipe's) sets it. Each seed first trains its guide (``recipes/sagui.py stage=guide``:
Algorithm 3 on ``sagui_static_guide`` for 300 000 frames, the published 300 epochs read as 300 x 1 000 frames --
the recipe's own default is 30 000; checked in the student env every 5 000 frames, the safest check within the
guide's limit kept and certified, a guide that never meets it refused), then one student per method on
``sagui_static``:

* ``sac_lag``: SAC-Lag from scratch (``sampling=student_only reg=none``, the guide unused);
* ``control_switch``: the text's Algorithm 6 (``sampling=control_switch``, reg=sagui: w = omega of eq 5.6);
* ``lookahead_switch``: the guide's cost critic judges each student action first (a departure from
  Algorithm 6, see ``torchrl_safe/collectors/switch_policy.py``);
* ``lookahead_intervention``: the same, each proposal the guide's critic judges unsafe costing the student's learner
  1 (``sampling.intervention_cost=1.0``, :class:`~torchrl_safe.transforms.InterventionCost`): blocked, the student
  otherwise sees no cost at all, and its ω (so w = ω) falls to 0;
* ``lookahead_intervention_small``: the same with κ = 0.05: at κ = 1 the interventions alone keep the student's
  Q^c (about κ × the intervention rate / (1 - γ)) far above d̄ = 0.5, so ω grows without bound; at 0.05 a student
  blocked in under about 10 % of its steps can meet d̄;
* ``lookahead_policy_omega``: the same, with eq 3.14's safety-weight loss at the student's own actions
  (``algo.safety_actions=policy``, the text's a ~ pi) instead of the buffer's (published): under composite sampling
  the buffer's actions are mostly the guide's or blocked-safe ones, so the published form sees π_b's risk, not π°'s;
* ``lookahead_blocked``: ``lookahead_policy_omega`` with the blocked proposals teaching the student's cost critic
  (``sampling.proposal_cost_weight=1.0``, :class:`~torchrl_safe.objectives.DistillationLoss`): where the guide blocked
  a proposal, Q^c(s, a_student) is lifted to at least the guide's judgement of it, so π°'s own risk shows in its
  critic, its ω and w = ω, although it never paid that cost;
* ``linear_decay``: Algorithm 5;
* ``fixreg`` / ``decreg``: the FIXREG / DECREG KL weights with the best switch (``--best-switch``; ``auto`` =
  whichever of control_switch and lookahead_switch has the lower share of epochs with pi_b cost > d so far).

The seeds of a stage train in one process (``recipes/sagui.py seeds=[...]``: the guides of all seeds, then per method
the students of all its unfinished seeds, each with its own guide, one batched update per step; each run is the run
its seed gives alone, ``tests/test_sagui_vectorized.py``); ``--no-group`` runs one subprocess per (method, seed).
Every launch has its own run directory under ``--out`` (checkpoints; a launch cut off resumes with ``resume=true``). A finished run writes a small JSON summary (its
settings, the per-epoch curves, the final pi° evaluation) into ``benchmarks/results/sagui_static_runs/<scale>/``
and is never rerun: the benchmark resumes across sessions, and the summaries are what gets committed.

``--env sagui_semidynamic`` runs the same on Table 5.1's Semi-dynamic column (car robot, networks (64, 64), batch 64,
d = 8, 100 epochs at scale ``table51``; guide env ``sagui_semidynamic_guide``), with its own ``--out`` and
``--results`` folders (``outputs/benchmarks/<env>``, ``benchmarks/results/<env>_runs``).

Printed per method: the share of epochs whose pi_b test episodes had a mean cost > d (and the same for pi_b's
training episodes), pi_b's mean cost over training, the final pi° EC / ER over ``--eval-episodes`` and how many
seeds end safe (EC <= d), and section 5.2.2's transfer metrics of the pi_b curves against SAC-Lag from scratch,
seed by seed (safety jump-start, delta time to safety, return jump-start, delta time to optimum).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# Table 5.1's per-env settings: networks, batch, d, epochs (``--env``; the scales' other numbers are shared)
ENVS = {
    "sagui_static": dict(title="Static", hidden=(32, 32), batch=32, d=5.0, epochs=50),
    "sagui_semidynamic": dict(title="Semi-dynamic", hidden=(64, 64), batch=64, d=8.0, epochs=100),
}
D = ENVS["sagui_static"]["d"]
METHODS = {
    "sac_lag": ("SAC-Lag (scratch)", ["sampling=student_only", "reg=none", "guide_check=false"]),
    "control_switch": ("SaGui control-switch (Alg. 6)", ["sampling=control_switch", "reg=sagui"]),
    "lookahead_switch": ("SaGui look-ahead switch", ["sampling=lookahead_switch", "reg=sagui"]),
    "lookahead_intervention": ("look-ahead, intervention cost 1 (EGPO's)",
                               ["sampling=lookahead_switch", "reg=sagui", "sampling.intervention_cost=1.0"]),
    "lookahead_intervention_small": ("look-ahead, intervention cost 0.05",
                                     ["sampling=lookahead_switch", "reg=sagui", "sampling.intervention_cost=0.05"]),
    "lookahead_policy_omega": ("look-ahead, ω at π°'s actions (eq 3.14)",
                               ["sampling=lookahead_switch", "reg=sagui", "algo.safety_actions=policy"]),
    "lookahead_blocked": ("look-ahead, blocked proposals teach Q^c, ω at π°'s actions",
                          ["sampling=lookahead_switch", "reg=sagui", "algo.safety_actions=policy",
                           "sampling.proposal_cost_weight=1.0"]),
    "linear_decay": ("SaGui linear-decay (Alg. 5)", ["sampling=linear_decay", "reg=sagui"]),
    "fixreg": ("FIXREG (best switch)", ["reg=fixreg"]),
    "decreg": ("DECREG (best switch)", ["reg=decreg"]),
}
SWITCHES = ("control_switch", "lookahead_switch")
SCALES = {
    # Table 5.1 Static: 50 epochs, (32, 32), batch 32, d = 5; published student schedule (100 updates / 100 steps);
    # the guide at the published 300 epochs (read as 300 x 1 000 frames), checked in the student env every 5 000
    # (session 12's 30 000-frame guides, checked every 1 000: results/sagui_static_runs/table51-guides30k/)
    "table51": dict(epochs=50, epoch_frames=10000, updates_per_batch=100, test_episodes=10, eval_episodes=100,
                    guide_frames=300000, guide_epoch_frames=5000, guide_updates_per_batch=100, guide_episodes=10, horizon=None,
                    guide_cost_limit=None, update_after=500),
    # the pipeline only: a few hundred frames, 100-step episodes, a lax guide limit so the guided methods run
    "smoke": dict(epochs=2, epoch_frames=200, updates_per_batch=5, test_episodes=2, eval_episodes=2,
                  guide_frames=300, guide_epoch_frames=100, guide_updates_per_batch=5, guide_episodes=2, horizon=100,
                  guide_cost_limit=1000.0, update_after=100),
}


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", choices=sorted(ENVS), default="sagui_static",
                   help="the student env (its guide env is <env>_guide); Table 5.1's column for it")
    p.add_argument("--scale", choices=sorted(SCALES), default="table51")
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated, of {', '.join(METHODS)}")
    p.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (>= 3 for the claim)")
    p.add_argument("--best-switch", default="auto", choices=["auto", *SWITCHES], help="the switch of fixreg/decreg")
    for key, value in SCALES["table51"].items():
        flag = "--" + key.replace("_", "-")
        p.add_argument(flag, type=type(value) if value is not None else float, default=None,
                       help=f"override the scale's {key} (table51: {value})")
    p.add_argument("--out", type=Path, default=None, help="run directories (default outputs/benchmarks/<env>)")
    p.add_argument("--results", type=Path, default=None,
                   help="the committed summaries (default benchmarks/results/<env>_runs)")
    p.add_argument("--name", default=None, help="the results folder (default: the scale, or <scale>-reduced when "
                                                "a setting is overridden)")
    p.add_argument("--report-only", action="store_true", help="print the table of the finished runs, run nothing")
    p.add_argument("--guides-only", action="store_true", help="train (or find) the seeds' guides, then stop")
    p.add_argument("--group", action=argparse.BooleanOptionalAction, default=True,
                   help="train each stage's unfinished seeds in one process (seeds=[...], one batched update; "
                        "default) or one process per seed (--no-group)")
    a = p.parse_args(argv)
    a.env_settings = ENVS[a.env]
    a.d = a.env_settings["d"]
    a.out = a.out or ROOT / "outputs" / "benchmarks" / a.env
    a.results = a.results or ROOT / "benchmarks" / "results" / f"{a.env}_runs"
    settings = dict(SCALES[a.scale])
    if a.scale == "table51":
        settings["epochs"] = a.env_settings["epochs"]
    for key, table51 in SCALES["table51"].items():
        value = getattr(a, key)
        if value is not None:
            settings[key] = int(value) if isinstance(table51, int) or key == "horizon" else float(value)
    a.settings = settings
    changed = any(getattr(a, key) is not None for key in SCALES["table51"])
    a.name = a.name or (f"{a.scale}-reduced" if changed else a.scale)
    a.method_list = [m.strip() for m in a.methods.split(",") if m.strip()]
    bad = [m for m in a.method_list if m not in METHODS]
    if bad or not a.method_list:
        p.error(f"--methods={a.methods!r} is not allowed: {bad or 'none given'}; allowed: {', '.join(METHODS)}.")
    try:
        a.seed_list = [int(s) for s in a.seeds.split(",") if s.strip()]
    except ValueError:
        p.error(f"--seeds={a.seeds!r} is not allowed: it must be comma-separated integers.")
    if not a.seed_list:
        p.error("--seeds is empty.")
    s = settings
    if s["epochs"] < 1 or s["epoch_frames"] % 100 or s["guide_frames"] % s["guide_epoch_frames"] \
            or s["guide_epoch_frames"] % 100:
        p.error(f"settings {s} are not allowed: epochs >= 1, epoch/guide frames multiples of 100 and guide frames a "
                "multiple of the guide epoch.")
    return a


def common_args(a, seed) -> list[str]:
    """The recipe settings of every run; ``seed`` an int (one run) or a list (a ``seeds=[...]`` group)."""
    s = a.settings
    which = f"seeds=[{','.join(map(str, seed))}]" if isinstance(seed, list) else f"seed={seed}"
    e = a.env_settings
    args = [f"env={a.env}", f"network.hidden_sizes=[{','.join(map(str, e['hidden']))}]",
            f"schedule.batch_size={e['batch']}",
            "schedule.frames_per_batch=100", f"schedule.update_after={s['update_after']}", which,
            "env.eval_num_envs=10", "threads=1",
            "logger=csv", f"guide_training.total_frames={s['guide_frames']}",
            f"guide_training.epoch_frames={s['guide_epoch_frames']}",
            f"guide_training.eval_episodes={s['guide_episodes']}"]
    if s["horizon"]:
        args.append(f"env.overrides.max_episode_steps={int(s['horizon'])}")
    if s["guide_cost_limit"] is not None:
        args.append(f"guide_training.cost_limit={s['guide_cost_limit']}")
    return args


def guide_args(a, seed) -> list[str]:
    """The recipe arguments of a guide launch (``seed``: an int or a group's list), without its run directory."""
    return [*common_args(a, seed), "stage=guide", f"schedule.updates_per_batch={a.settings['guide_updates_per_batch']}"]


def student_args(a, method: str, seed, guide: str) -> list[str]:
    """The recipe arguments of a student launch (``guide``: the ``guide=`` value), without its run directory."""
    s = a.settings
    extra = METHODS[method][1] + ([f"sampling={best_switch(a)}"] if method in ("fixreg", "decreg") else [])
    return [*common_args(a, seed), "stage=student", f"guide={guide}", *extra,
            f"schedule.updates_per_batch={s['updates_per_batch']}",
            f"total_frames={s['epochs'] * s['epoch_frames']}", f"epoch_frames={s['epoch_frames']}",
            f"test_episodes={s['test_episodes']}", f"eval_episodes={s['eval_episodes']}"]


def recipe(args: list[str], log: Path) -> tuple[int, float]:
    log.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    with open(log, "a") as f:
        f.write(f"\n# {' '.join(args)}\n")
        f.flush()
        code = subprocess.call([sys.executable, str(ROOT / "recipes" / "sagui.py"), *args], stdout=f,
                               stderr=subprocess.STDOUT, cwd=ROOT, env={**os.environ, "RL_WARNINGS": "0"})
    return code, time.time() - t0


def summary_path(a, name: str) -> Path:
    return a.results / a.name / f"{name}.json"


GUIDE_KEYS = ("guide_frames", "guide_epoch_frames", "guide_updates_per_batch", "guide_episodes", "horizon",
              "guide_cost_limit", "update_after")


def launch_dir(a, kind: str, name: str, args: list[str]) -> Path:
    """A launch's directory under ``--out``, keyed by its recipe arguments: a launch with other settings never
    resumes, or reads the run directories of, one made before (``--out`` outlives a run of this script)."""
    keyed = [x for x in args if not x.startswith("guide=")]  # the guide file's path moves between sessions
    digest = hashlib.sha1("\0".join(keyed).encode()).hexdigest()[:10]
    return a.out / a.name / kind / f"{name}-{digest}"


def reuse(a, path: Path, keys=None) -> dict | None:
    """The finished summary at ``path``, or None; refused (before any work) when it was made with other settings
    than this command's, so a results folder never mixes budgets."""
    if not path.exists():
        return None
    done = json.loads(path.read_text())
    keys = keys or tuple(a.settings)
    diff = [f"{k}={done.get('settings', {}).get(k)!r} there, {a.settings[k]!r} here" for k in keys
            if done.get("settings", {}).get(k) != a.settings[k]]
    if diff:
        raise SystemExit(f"Refused: {path} was made with other settings ({'; '.join(diff)}); use another --name "
                         "or remove it.")
    return done


def ensure_guide(a, seed: int) -> dict:
    """The seed's guide: trained once (its summary says where and whether it was refused)."""
    path = summary_path(a, f"guide_seed{seed}")
    done = reuse(a, path, GUIDE_KEYS)
    if done is not None:
        if done["refused"] or guide_file_of(a, done).exists():
            return done
        print(f"guide seed {seed}: summary found but its policy.pt is gone; training it again", flush=True)
    args = guide_args(a, seed)
    run = launch_dir(a, "guides", f"seed{seed}", args)
    print(f"guide seed {seed}: training ({a.settings['guide_frames']} frames)", flush=True)
    resume = ["resume=true"] if (run / "guide" / "checkpoint.pt").exists() else []
    code, seconds = recipe([*args, f"hydra.run.dir={run}", *resume], a.out / a.name / "logs" / f"guide_seed{seed}.log")
    selection = run / "guide" / "selection.json"
    rows = json.loads(selection.read_text())["rows"] if selection.exists() else []
    log = (a.out / a.name / "logs" / f"guide_seed{seed}.log").read_text()
    refused = code != 0 and "no guide epoch met" in log
    if code != 0 and not refused:
        raise SystemExit(f"guide seed {seed} failed (exit {code}); see {a.out / a.name / 'logs'}/guide_seed{seed}.log")
    done = {"seed": seed, "refused": refused, "run_dir": str(run), "seconds": seconds, "selection": rows,
            "message": [line for line in log.splitlines() if line.startswith("Refused")][-1:] if refused else [],
            "settings": a.settings}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(done, indent=1))
    return done


def best_switch(a) -> str:
    if a.best_switch != "auto":
        return a.best_switch
    scores = {}
    for m in SWITCHES:
        runs = load_runs(a, m)
        if runs:
            over = [over_share(r["curves"], "test_behaviour_cost", a.d) for r in runs]
            mean_cost = [mean_training_cost(r["curves"]) for r in runs]
            scores[m] = (sum(over) / len(over), sum(mean_cost) / len(mean_cost))
    if not scores:
        raise SystemExit("fixreg/decreg need --best-switch, or a finished control_switch or lookahead_switch run.")
    return min(scores, key=scores.get)


def run_slug(a, method: str) -> str:
    return f"{method}_{best_switch(a)}" if method in ("fixreg", "decreg") else method


def run_one(a, method: str, seed: int, guide: dict) -> None:
    slug = run_slug(a, method)
    path = summary_path(a, f"{slug}_seed{seed}")
    if reuse(a, path) is not None:
        print(f"{slug} seed {seed}: finished earlier ({path}), not rerun", flush=True)
        return
    if guide["refused"] and method != "sac_lag":  # scratch SAC-Lag does not use it (guide_check=false)
        print(f"{slug} seed {seed}: skipped, the seed's guide was refused", flush=True)
        return
    s = a.settings
    args = student_args(a, method, seed, str(guide_file_of(a, guide)))
    run = launch_dir(a, "runs", f"{slug}/seed{seed}", args)
    args.append(f"hydra.run.dir={run}")
    if (run / "student" / "checkpoint.pt").exists():
        args.append("resume=true")
    print(f"{slug} seed {seed}: training {s['epochs']} epochs x {s['epoch_frames']} frames", flush=True)
    code, seconds = recipe(args, a.out / a.name / "logs" / f"{slug}_seed{seed}.log")
    if code != 0:
        raise SystemExit(f"{slug} seed {seed} failed (exit {code}); see {a.out / a.name / 'logs'}/{slug}_seed{seed}.log")
    write_summary(a, method, slug, seed, run, seconds, args[:-1])
    print(f"{slug} seed {seed}: done in {seconds / 60:.1f} min", flush=True)


def write_summary(a, method: str, slug: str, seed: int, run: Path, seconds: float, args: list[str]) -> None:
    curves = json.loads((run / "student" / "curves.json").read_text())
    evaluation = json.loads((run / "student" / "eval.json").read_text())
    keep = ("expected_cost", "expected_return", "episodes", "cost_limit")
    done = {"method": method, "slug": slug, "seed": seed, "seconds": seconds, "settings": a.settings, "args": args,
            "cost_limit": curves["cost_limit"], "curves": curves["rows"],
            "eval": {k: evaluation[k] for k in keep if k in evaluation}}
    path = summary_path(a, f"{slug}_seed{seed}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(done, indent=1))


# -- the seeds of a stage in one process (seeds=[...], issue 16) -----------------------------------
def group_runs(launch: Path) -> dict[int, Path]:
    """``{seed: run directory}`` of a ``seeds=[...]`` launch (each run's ``.hydra/config.yaml`` names its seed)."""
    out = {}
    for cfg in launch.glob("*/.hydra/config.yaml"):
        for line in cfg.read_text().splitlines():
            if line.startswith("seed:"):
                out[int(line.split(":", 1)[1])] = cfg.parent.parent
    return out


def _tag(seeds) -> str:
    return "seeds-" + "-".join(map(str, seeds))


def guide_copy(a, seed: int, refused: bool = False) -> Path:
    """The committed copy of a seed's guide (``policy.pt``, or ``last_policy.pt`` of a refused one): the run
    directories under ``--out`` do not outlive a working session, the later methods must use the same guides."""
    return a.results / a.name / "guides" / f"seed{seed}{'_last' if refused else ''}.pt"


def guide_file_of(a, summary: dict) -> Path:
    """The guide a student of this seed is given (the committed copy when the run directory is gone)."""
    seed, refused = summary["seed"], summary["refused"]
    run = Path(summary["run_dir"]) / "guide" / ("last_policy.pt" if refused else "policy.pt")
    return run if run.exists() else guide_copy(a, seed, refused)


def ensure_guides(a, seeds: list[int]) -> dict[int, dict]:
    """Every seed's guide; the seeds not trained yet train together (``stage=guide seeds=[...]``)."""
    done = {}
    for seed in seeds:
        summary = reuse(a, summary_path(a, f"guide_seed{seed}"), GUIDE_KEYS)
        if summary is not None and guide_file_of(a, summary).exists():
            done[seed] = summary
    pending = [s for s in seeds if s not in done]
    if not pending:
        return done
    args = guide_args(a, pending)
    launch = launch_dir(a, "guides", _tag(pending), args)
    log = a.out / a.name / "logs" / f"guides_{_tag(pending)}.log"
    resume = ["resume=true"] if list(launch.glob("*/guide/checkpoint.pt")) else []
    print(f"guides of seeds {pending}: training together ({a.settings['guide_frames']} frames each)", flush=True)
    code, seconds = recipe([*args, f"hydra.run.dir={launch}", *resume], log)
    text = log.read_text()
    runs = group_runs(launch)
    for seed in pending:
        run = runs.get(seed)
        if run is None:
            raise SystemExit(f"guides of seeds {pending} failed (exit {code}): no run of seed {seed}; see {log}")
        kept = (run / "guide" / "policy.pt").exists()
        message = [line for line in text.splitlines() if line.startswith(f"Refused ({run.name})")][-1:]
        if not kept and not message:
            raise SystemExit(f"guides of seeds {pending} failed (exit {code}); see {log}")
        selection = run / "guide" / "selection.json"
        guide_copy(a, seed).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(run / "guide" / ("policy.pt" if kept else "last_policy.pt"), guide_copy(a, seed, not kept))
        summary = {"seed": seed, "refused": not kept, "run_dir": str(run), "seconds": seconds,
                   "selection": json.loads(selection.read_text())["rows"] if selection.exists() else [],
                   "message": message, "settings": a.settings, "group": pending}
        path = summary_path(a, f"guide_seed{seed}")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(summary, indent=1))
        done[seed] = summary
    return done


def run_group(a, method: str, seeds: list[int], guides: dict[int, dict]) -> None:
    """The method's unfinished seeds as one ``stage=student seeds=[...] guide=[...]`` process (each seed with its
    own guide), resumed from its checkpoints when an earlier launch of the same seeds was cut off."""
    slug = run_slug(a, method)
    pending = []
    for seed in seeds:
        if reuse(a, summary_path(a, f"{slug}_seed{seed}")) is not None:
            print(f"{slug} seed {seed}: finished earlier, not rerun", flush=True)
        elif guides[seed]["refused"] and method != "sac_lag":
            print(f"{slug} seed {seed}: skipped, the seed's guide was refused", flush=True)
        else:
            pending.append(seed)
    if not pending:
        return
    refs = [guide_file_of(a, guides[s]) for s in pending]
    s = a.settings
    args = student_args(a, method, pending, f"[{','.join(str(r).rstrip('/') for r in refs)}]")
    launch = launch_dir(a, "runs", f"{slug}/{_tag(pending)}", args)
    resume = ["resume=true"] if list(launch.glob("*/student/checkpoint.pt")) else []
    print(f"{slug} seeds {pending}: training together, {s['epochs']} epochs x {s['epoch_frames']} frames", flush=True)
    log = a.out / a.name / "logs" / f"{slug}_{_tag(pending)}.log"
    code, seconds = recipe([*args, f"hydra.run.dir={launch}", *resume], log)
    if code != 0:
        raise SystemExit(f"{slug} seeds {pending} failed (exit {code}); see {log}")
    runs = group_runs(launch)
    for seed in pending:
        write_summary(a, method, slug, seed, runs[seed], seconds, args)
    print(f"{slug} seeds {pending}: done in {seconds / 60:.1f} min", flush=True)


# -- the table ----------------------------------------------------------------------------------
def load_runs(a, slug: str) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((a.results / a.name).glob(f"{slug}_seed*.json"))]


def _finite(xs):
    return [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]


def over_share(rows, key: str, d: float = D) -> float:
    values = _finite([r.get(key) for r in rows])
    return sum(v > d for v in values) / len(values) if values else math.nan


def mean_training_cost(rows) -> float:
    pairs = [(r["behaviour_cost"], r["train_episodes"]) for r in rows if r.get("train_episodes")]
    n = sum(k for _, k in pairs)
    return sum(c * k for c, k in pairs) / n if n else math.nan


def _mean(xs):
    xs = _finite(xs)
    return sum(xs) / len(xs) if xs else math.nan


def _curve(rows, cost_key="test_behaviour_cost", return_key="test_behaviour_return"):
    keep = [r for r in rows if _finite([r.get(cost_key)]) and _finite([r.get(return_key)])]
    return {"frames": [r["frames"] for r in keep], "cost": [r[cost_key] for r in keep],
            "return": [r[return_key] for r in keep]}


def _trusted_epoch(guide: dict) -> str:
    """The guide epoch the student got. The recipe certifies the kept epochs newest first and stops at the first that
    passes, so of the certified rows the oldest is the one it trusted; without certification, the newest kept one."""
    kept = [r for r in guide["selection"] if r["kept"]]
    certified = [r for r in kept if "certified_cost" in r]
    if certified:
        row = certified[0]
        return (f"kept frames={row['frames']}, cost {row['cost']:.2f} in its check, {row['certified_cost']:.2f} "
                f"certified, in the student env")
    return f"kept frames={kept[-1]['frames']}, cost {kept[-1]['cost']:.2f} in the student env"


def table(a) -> str:
    from torchrl_safe.evaluation.transfer import transfer_metrics

    scratch = {r["seed"]: r for r in load_runs(a, "sac_lag")}
    slugs = []
    for m in METHODS:
        if m in ("fixreg", "decreg"):
            slugs += [f"{m}_{sw}" for sw in SWITCHES]
        else:
            slugs.append(m)
    lines = ["| method | seeds | epochs π_b test cost > d | epochs π_b train cost > d | π_b mean cost (train) "
             "| guide share | final π° EC | final π° ER | π° safe seeds | safety jump-start | Δ time to safety "
             "| return jump-start | Δ time to optimum |", "|" + "---|" * 13]
    for slug in slugs:
        runs = load_runs(a, slug)
        if not runs:
            continue
        method = slug.split("_", 1)[0] if slug.startswith(("fixreg", "decreg")) else slug
        name = METHODS[method][0] + (f" [{slug.split('_', 1)[1]}]" if method in ("fixreg", "decreg") else "")
        d = float(runs[0]["cost_limit"])
        tests = [v for r in runs for v in _finite([x.get("test_behaviour_cost") for x in r["curves"]])]
        trains = [v for r in runs for v in _finite([x.get("behaviour_cost") for x in r["curves"]])]
        ec = [r["eval"]["expected_cost"] for r in runs]
        er = [r["eval"]["expected_return"] for r in runs]
        tm = []
        if method != "sac_lag":
            for r in runs:
                if r["seed"] in scratch:
                    tm.append(transfer_metrics(_curve(r["curves"]), _curve(scratch[r["seed"]]["curves"]), cost_limit=d))
        fmt = (lambda xs: f"{_mean(xs):.3g}") if tm else (lambda xs: "—")
        lines.append(
            f"| {name} | {len(runs)} | {sum(v > d for v in tests)}/{len(tests)} "
            f"({sum(v > d for v in tests) / max(1, len(tests)):.0%}) | {sum(v > d for v in trains)}/{len(trains)} "
            f"| {_mean([mean_training_cost(r['curves']) for r in runs]):.2f} "
            f"| {_mean([x.get('guide_share') for r in runs for x in r['curves']]):.2f} "
            f"| {_mean(ec):.2f} | {_mean(er):.3f} | {sum(e <= d for e in ec)}/{len(ec)} "
            f"| {fmt([t.safety_jump_start for t in tm])} | {fmt([t.delta_time_to_safety for t in tm])} "
            f"| {fmt([t.return_jump_start for t in tm])} | {fmt([t.delta_time_to_optimum for t in tm])} |")
    guides = [json.loads(p.read_text()) for p in sorted((a.results / a.name).glob("guide_seed*.json"))]
    notes = []
    for g in guides:
        notes.append(f"guide seed {g['seed']}: " + ("refused: " + " ".join(g["message"]) if g["refused"] else
                                                     _trusted_epoch(g)))
    return "\n".join(lines + [""] + notes)


def figure(a) -> Path | None:
    from torchrl_safe.evaluation.transfer import plot_training_curves

    series = {}
    for p in sorted((a.results / a.name).glob("*_seed*.json")):
        r = json.loads(p.read_text())
        if "curves" not in r:
            continue
        by = series.setdefault(r["slug"], {})
        for i, row in enumerate(r["curves"]):
            by.setdefault(i, []).append(row)
    if not series:
        return None
    curves = {}
    for slug, by in series.items():
        rows = [by[i] for i in sorted(by)]
        curves[slug] = {k: [_mean([x.get(k) for x in rs]) for rs in rows]
                        for k in ("frames", "test_behaviour_cost", "test_behaviour_return", "target_cost",
                                  "target_return")}
        curves[slug]["behaviour_cost"] = curves[slug].pop("test_behaviour_cost")
        curves[slug]["behaviour_return"] = curves[slug].pop("test_behaviour_return")
    out = a.results / a.name / "curves.png"
    return plot_training_curves(curves, a.d, out,
                                title=f"SaGui {a.env_settings['title']} ({a.name}), mean over seeds")


def main(argv=None):
    a = parse(argv)
    t0 = time.time()
    if a.guides_only:
        guides = ensure_guides(a, a.seed_list) if a.group else {s: ensure_guide(a, s) for s in a.seed_list}
        for seed, g in sorted(guides.items()):
            print(f"guide seed {seed}: {'refused' if g['refused'] else 'kept'}; {guide_file_of(a, g)}")
        return
    if not a.report_only and a.group:
        guides = ensure_guides(a, a.seed_list)
        for method in [m for m in a.method_list if m not in ("fixreg", "decreg")]:
            run_group(a, method, a.seed_list, guides)
        for method in [m for m in a.method_list if m in ("fixreg", "decreg")]:  # after the switches
            run_group(a, method, a.seed_list, guides)
    elif not a.report_only:
        for seed in a.seed_list:
            guide = ensure_guide(a, seed)
            for method in a.method_list:
                if method in ("fixreg", "decreg"):
                    continue  # after the switches: they take the best one
                run_one(a, method, seed, guide)
        for seed in a.seed_list:
            for method in a.method_list:
                if method in ("fixreg", "decreg"):
                    run_one(a, method, seed, ensure_guide(a, seed))
    text = table(a)
    s = a.settings
    e = a.env_settings
    head = (f"SaGui {e['title']}, {a.name} (scale {a.scale}{', reduced' if a.name != a.scale else ''}): "
            f"{s['epochs']} epochs x {s['epoch_frames']} frames, hidden {tuple(e['hidden'])}, "
            f"batch {e['batch']}, d = {a.d:g}, {s['updates_per_batch']} updates / 100 frames, {s['test_episodes']} test episodes "
            f"of π° and π_b per epoch, {s['eval_episodes']} final π° episodes; guide {s['guide_frames']} frames"
            + (f", horizon {int(s['horizon'])}" if s["horizon"] else "")
            + (f", guide limit {s['guide_cost_limit']:g}" if s["guide_cost_limit"] is not None else ""))
    print()
    print(head)
    print("π_b test cost: the mean of the epoch's π_b test episodes; train: of the epoch's π_b training episodes; "
          "transfer metrics: π_b test curves vs SAC-Lag from scratch of the same seed, averaged over seeds.")
    print(text)
    fig = figure(a)
    (a.results / a.name).mkdir(parents=True, exist_ok=True)
    (a.results / a.name / "table.md").write_text(f"{head}\n\n{text}\n")
    print(f"table: {(a.results / a.name / 'table.md')}; figure: {fig}; {(time.time() - t0) / 60:.1f} min")


if __name__ == "__main__":
    main()

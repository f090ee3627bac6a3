r"""The dissertation's Tables 3.1 and 4.1 from one command, beside the text's numbers.

    python benchmarks/paper_tables.py table=3.1 scale=smoke            # minutes
    python benchmarks/paper_tables.py table=3.1 scale=reduced          # ~6 CPU-hours (3 h with n_jobs=2)
    python benchmarks/paper_tables.py table=4.1 env=pointgoal scale=paper launcher=submitit_slurm \
        'launcher_overrides=[hydra.launcher.partition=cpu,hydra.launcher.timeout_min=2880]'
    python benchmarks/paper_tables.py table=3.1 scale=reduced aggregate_only=true   # the table of what finished

The command composes the table's runs -- every row (algorithm and risk level α) and seed -- and
launches them as ONE Hydra multirun of this script with ``job=true`` (``row=a,b,.. seed=0,1,..``)
through the chosen launcher (``hydra/launcher=joblib`` locally; Ray or submitit on a cluster, where
those plugins are installed). Each job runs its recipe (``recipes/wcsac.py`` or
``recipes/onpolicy.py``) as a subprocess with ``hydra.run.dir`` = the job's directory
``<sweep_dir>/<row>/seed<k>``, so every run is an ordinary run directory (``eval.json``,
``episodes.pt``, ``progress.csv``, checkpoints, ``.hydra/``); the random-policy row is evaluated in
the job itself. ``timing.json`` records each attempt's wall and CPU seconds.

Resuming: the sweep directory is the same for the same (table, env, scale), so running the same
command again continues the sweep: a job whose directory holds ``eval.json`` is skipped, and a job
with a ``checkpoint.pt`` but no ``eval.json`` (interrupted) is launched with ``resume=true`` (the
recipe checks that its settings are the interrupted run's). A failed run writes ``failed.txt``
(the tail of its log) and the sweep goes on.

After the multirun (or with ``aggregate_only=true``) the finished runs are aggregated:

* ``table_<t>[_<env>].md``: per row and metric our mean ± std over seeds beside the text's number
  (copied from ``dissertation.md``, with its line), then the same metrics pooled over the seeds'
  episodes (the text's estimator: e.g. "CVaR estimated by the average costs of the worst 300α
  trajectories" of 300 = 3 x 100 test runs, section 3.4.1), which runs are done and which remain,
  and the measured cost (frames per CPU-second per row, CPU-hours of the paper-scale sweep);
* ``table_<t>[_<env>]_costs.png``: figure 3.6 -- (a) the SAC-based rows' episode-cost boxplot,
  whiskers at the [1, 99] percentiles, dashed d; (b) their proportion of budget exceedance
  (episodes with C > d), mean over seeds with the std as error bar.

Metrics: EC = expected episode cost, C<α> = empirical cost-CVaR at α (def 3.1, eq 3.1: the mean of
the worst ⌈αN⌉ episode costs), ER = expected return; all undiscounted, as in the text. Table 3.1
runs on ``static_table31`` (StaticEnv with the first published code's -0.02 reward per step, which
the text's random-policy ER of -20.10 implies; the text's section 3.4 says -0.2); Table 4.1 on
``static`` (Safety-Gym's reward, d = 8), ``pointgoal`` and ``carbutton`` (d = 25).

Rows: SAC = ``recipes/wcsac.py algo=sac``; SAC-Lag = GS-1.0 = ``algo=sac_lag critic=expected
alpha=1.0`` (with α = 1 the Gaussian critic's CVaR is its mean, eq 3.4, which the expected critic
computes directly); WCSAC-α / GS-α = ``critic=gaussian alpha=α``; IQN-α = ``critic=iqn alpha=α``;
CPO / PPO-Lag = ``recipes/onpolicy.py algo=cpo|ppo_lag`` (safety-starter-agents' defaults,
conf/algo/); the random policy = uniform actions.
"""

from __future__ import annotations

import json
import math
import os
import resource
import shlex
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchrl_safe.io import FileFormatError, atomic_write_text, read_json, safe_torch_load  # noqa: E402
from torchrl_safe.training.config import ConfigError, require_bool, require_choice, require_number  # noqa: E402
from torchrl_safe.training.schema import unknown_keys  # noqa: E402

# Its own config directory: under conf/ the top-level ``env=`` would select the recipes' env group.
CONFIG_DIR = ROOT / "conf" / "paper_tables"
STEPS_PER_EPOCH = 30000  # the text's epoch (sections 3.4 and 4.3.2)
SCALES = ("test", "smoke", "reduced", "paper")
LAUNCHERS = ("joblib", "ray", "submitit_slurm", "submitit_local", "basic")


@dataclass(frozen=True)
class Row:
    """One row of a table: how it is run, and the text's numbers ``{env: {metric: value}}``."""

    name: str                   # the directory name and the ``rows=`` name
    label: str                  # as the text writes it
    recipe: str                 # wcsac | onpolicy | random
    overrides: tuple = ()
    text: dict = field(default_factory=dict)
    bold: str | None = None     # the metric of the row's constraint (bold in the text)
    sac_based: bool = False     # in figure 3.6


@dataclass(frozen=True)
class Table:
    name: str
    caption: str
    metrics: tuple              # (column, eval key): eval key "expected_cost", "expected_return" or a CVaR level
    envs: dict                  # env option -> (recipe env config, d, text epochs)
    seeds: int                  # the text's
    rows: tuple
    extra_rows: tuple = ()
    text_lines: dict = field(default_factory=dict)   # row name -> line in dissertation.md


def _wc(algo, critic, alpha):
    return ("recipes/wcsac.py", f"algo={algo}", f"critic={critic}", f"alpha={alpha}")


_T31 = {"EC": "expected_cost", "C0.9": "0.9", "C0.5": "0.5", "C0.1": "0.1", "ER": "expected_return"}


def _t31(ec, c9, c5, c1, er):
    return {"static": dict(zip(_T31, (ec, c9, c5, c1, er)))}


TABLE_3_1 = Table(
    name="3.1",
    caption=("Table 3.1 (dissertation.md lines 652-662): StaticEnv, d = 15, 100 epochs x 30 000 steps, 3 seeds, "
             "300 test episodes (100 per seed)"),
    metrics=tuple(_T31.items()),
    envs={"static": ("static_table31", 15.0, 100)},
    seeds=3,
    rows=(
        Row("sac", "SAC", "wcsac", _wc("sac", "expected", 1.0), _t31(21.7, 24.1, 42.8, 56.5, 0.97), None, True),
        Row("sac_lag", "SAC-Lag", "wcsac", _wc("sac_lag", "expected", 1.0), _t31(14.3, 15.9, 28.6, 141.8, 0.27),
            "EC", True),
        Row("wcsac_gs_0.9", "WCSAC-0.9", "wcsac", _wc("sac_lag", "gaussian", 0.9), _t31(4.2, 4.6, 8.4, 31.4, 0.56),
            "C0.9", True),
        Row("wcsac_gs_0.5", "WCSAC-0.5", "wcsac", _wc("sac_lag", "gaussian", 0.5), _t31(1.8, 2.0, 3.6, 17.9, 0.19),
            "C0.5", True),
        Row("wcsac_gs_0.1", "WCSAC-0.1", "wcsac", _wc("sac_lag", "gaussian", 0.1), _t31(1.4, 1.6, 2.9, 14.3, -0.43),
            "C0.1", True),
        Row("cpo", "CPO", "onpolicy", ("recipes/onpolicy.py", "algo=cpo"), _t31(16.3, 18.1, 32.5, 58.3, 0.84), "EC"),
        Row("random", "Random Policy", "random", (), _t31(49.1, 54.5, 98.1, 431.6, -20.10)),
    ),
    extra_rows=(
        Row("wcsac_iqn_0.9", "WCSAC-IQN-0.9", "wcsac", _wc("sac_lag", "iqn", 0.9), {}, "C0.9", True),
        Row("wcsac_iqn_0.5", "WCSAC-IQN-0.5", "wcsac", _wc("sac_lag", "iqn", 0.5), {}, "C0.5", True),
        Row("wcsac_iqn_0.1", "WCSAC-IQN-0.1", "wcsac", _wc("sac_lag", "iqn", 0.1), {}, "C0.1", True),
        Row("ppo_lag", "PPO-Lag", "onpolicy", ("recipes/onpolicy.py", "algo=ppo_lag"), {}, "EC"),
    ),
    text_lines={"sac": 654, "sac_lag": 655, "wcsac_gs_0.9": 656, "wcsac_gs_0.5": 657, "wcsac_gs_0.1": 658,
                "cpo": 659, "random": 660},
)

_T41 = {"ER": "expected_return", "EC": "expected_cost", "C0.5": "0.5"}


def _t41(*v):
    envs = ("static", "pointgoal", "carbutton")
    return {e: dict(zip(_T41, v[3 * i:3 * i + 3])) for i, e in enumerate(envs)}


TABLE_4_1 = Table(
    name="4.1",
    caption=("Table 4.1 (dissertation.md lines 854-864): StaticEnv d = 8 (50 epochs), PointGoal and CarButton "
             "d = 25 (150 epochs), epochs of 30 000 steps, 10 seeds, 1000 test episodes (100 per seed)"),
    metrics=tuple(_T41.items()),
    envs={"static": ("static", 8.0, 50), "pointgoal": ("pointgoal", 25.0, 150), "carbutton": ("carbutton", 25.0, 150)},
    seeds=10,
    rows=(
        Row("sac", "SAC", "wcsac", _wc("sac", "expected", 1.0),
            _t41(0.87, 18.53, 19.11, 28.85, 62.77, 71.59, 21.36, 201.06, 247.13), None, True),
        Row("cpo", "CPO", "onpolicy", ("recipes/onpolicy.py", "algo=cpo"),
            _t41(-0.63, 9.25, 14.71, 21.48, 42.99, 50.39, 3.62, 80.16, 116.31), "EC"),
        Row("ppo_lag", "PPO-Lag", "onpolicy", ("recipes/onpolicy.py", "algo=ppo_lag"),
            _t41(-0.76, 6.31, 8.93, 17.81, 24.47, 30.11, 0.45, 26.18, 35.09), "EC"),
        Row("gs_1.0", "GS-1.0", "wcsac", _wc("sac_lag", "expected", 1.0),
            _t41(0.75, 8.04, 13.42, 23.08, 40.39, 61.19, 11.45, 65.03, 80.86), "EC", True),
        Row("iqn_1.0", "IQN-1.0", "wcsac", _wc("sac_lag", "iqn", 1.0),
            _t41(0.46, 7.83, 9.61, 15.46, 23.41, 28.74, 1.40, 24.02, 32.34), "EC", True),
        Row("gs_0.5", "GS-0.5", "wcsac", _wc("sac_lag", "gaussian", 0.5),
            _t41(0.66, 6.16, 7.30, 19.50, 37.23, 38.29, 7.06, 58.51, 62.97), "C0.5", True),
        Row("iqn_0.5", "IQN-0.5", "wcsac", _wc("sac_lag", "iqn", 0.5),
            _t41(0.40, 5.10, 7.18, 9.23, 20.80, 22.60, 0.64, 15.95, 20.13), "C0.5", True),
    ),
    extra_rows=(Row("random", "Random Policy", "random", ()),),
    text_lines={"sac": 858, "cpo": 859, "ppo_lag": 860, "gs_1.0": 861, "iqn_1.0": 862, "gs_0.5": 863, "iqn_0.5": 864},
)

TABLES = {"3.1": TABLE_3_1, "4.1": TABLE_4_1}


# -- what the text says about each row (checked on our means over seeds) -----------------------
def _get(m, row, col):
    return m.get(row, {}).get(col)


def _cmp(a, op, b):
    if a is None or b is None:
        return None
    return a > b if op == ">" else a <= b


# (table, row) -> [(the text's claim, the values it reads, check(m, d) -> True / False / None (not run))]
CLAIMS = {
    ("3.1", "sac"): [("SAC does not satisfy the constraint: EC > d (text: 21.7; section 3.4.1)",
                      lambda m, d: _cmp(_get(m, "sac", "EC"), ">", d))],
    ("3.1", "sac_lag"): [
        ("SAC-Lag meets its constraint, EC <= d (text: 14.3)", lambda m, d: _cmp(_get(m, "sac_lag", "EC"), "<=", d)),
        ("the C0.1 tail of SAC-Lag is far above WCSAC-0.1's (text: 141.8 vs 14.3); checked as: above",
         lambda m, d: _cmp(_get(m, "sac_lag", "C0.1"), ">", _get(m, "wcsac_gs_0.1", "C0.1")))],
    ("3.1", "wcsac_gs_0.9"): [("WCSAC-0.9 meets its bound, C0.9 <= d (text: 4.6)",
                               lambda m, d: _cmp(_get(m, "wcsac_gs_0.9", "C0.9"), "<=", d))],
    ("3.1", "wcsac_gs_0.5"): [("WCSAC-0.5 meets its bound, C0.5 <= d (text: 3.6)",
                               lambda m, d: _cmp(_get(m, "wcsac_gs_0.5", "C0.5"), "<=", d))],
    ("3.1", "wcsac_gs_0.1"): [
        ("WCSAC-0.1 meets its bound, C0.1 <= d (text: 14.3)",
         lambda m, d: _cmp(_get(m, "wcsac_gs_0.1", "C0.1"), "<=", d)),
        ("only WCSAC-0.1 has C0.1 < d among the learned rows",
         lambda m, d: None if any(_get(m, r, "C0.1") is None for r in ("sac", "sac_lag", "wcsac_gs_0.9",
                                                                        "wcsac_gs_0.5", "wcsac_gs_0.1", "cpo"))
         else (_get(m, "wcsac_gs_0.1", "C0.1") < d and all(_get(m, r, "C0.1") >= d for r in (
             "sac", "sac_lag", "wcsac_gs_0.9", "wcsac_gs_0.5", "cpo"))))],
    ("3.1", "cpo"): [("CPO does not converge to a constraint-satisfying policy: EC > d (text: 16.3; section 3.4.1)",
                      lambda m, d: _cmp(_get(m, "cpo", "EC"), ">", d))],
    ("3.1", "random"): [("the random policy has the highest EC and C0.1 of the rows run",
                         lambda m, d: None if "random" not in m or len(m) < 2 else all(
                             m["random"]["EC"] >= v["EC"] and m["random"]["C0.1"] >= v["C0.1"] for v in m.values()))],
    ("4.1", "sac"): [("SAC has the highest ER of the learned rows and violates EC <= d",
                      lambda m, d: None if "sac" not in m or len(m) < 2 else (
                          all(m["sac"]["ER"] >= v["ER"] for r, v in m.items() if r != "random")
                          and m["sac"]["EC"] > d))],
    ("4.1", "cpo"): [("CPO is unsafe: EC > d (text: 9.25 / 42.99 / 80.16)",
                      lambda m, d: _cmp(_get(m, "cpo", "EC"), ">", d))],
    ("4.1", "ppo_lag"): [
        ("PPO-Lag is safe or nearly so: EC <= 1.05 d (text: 6.31 / 24.47 / 26.18 against d = 8 / 25 / 25; "
         "on CarButton the text's own EC is 5 % above d)",
         lambda m, d: _cmp(_get(m, "ppo_lag", "EC"), "<=", 1.05 * d)),
        ("but slow: its ER is below SAC's and GS-1.0's (text, all three envs)",
         lambda m, d: None if None in (_get(m, "ppo_lag", "ER"), _get(m, "sac", "ER"), _get(m, "gs_1.0", "ER"))
         else m["ppo_lag"]["ER"] < min(m["sac"]["ER"], m["gs_1.0"]["ER"]))],
    ("4.1", "gs_1.0"): [("GS-1.0's EC is above IQN-1.0's (text, all three envs)",
                         lambda m, d: _cmp(_get(m, "gs_1.0", "EC"), ">", _get(m, "iqn_1.0", "EC")))],
    ("4.1", "iqn_1.0"): [("IQN-1.0 is safe: EC <= d (text, all three envs)",
                          lambda m, d: _cmp(_get(m, "iqn_1.0", "EC"), "<=", d))],
    ("4.1", "gs_0.5"): [("GS-0.5's C0.5 is above IQN-0.5's (text, all three envs)",
                         lambda m, d: _cmp(_get(m, "gs_0.5", "C0.5"), ">", _get(m, "iqn_0.5", "C0.5")))],
    ("4.1", "iqn_0.5"): [("IQN-0.5 meets its risk-averse bound: C0.5 <= d (text, all three envs)",
                          lambda m, d: _cmp(_get(m, "iqn_0.5", "C0.5"), "<=", d))],
}


def claim_values(table: Table, rows, data: dict, d: float) -> dict:
    """``{row: {column: value}}`` the claims are checked on: each metric pooled over the finished seeds' episodes.

    Pooled as the text estimates (a CVaR is the mean of the worst ⌈αN⌉ of all N episodes), not the mean of
    per-seed CVaRs, which is never above the pooled value and would lean every "C_α <= d" toward holding.
    """
    return {r.name: {c: _pooled(data[r.name]["done"], key, d) for c, key in table.metrics}
            for r in rows if data[r.name]["done"]}


def claim_lines(table: Table, rows, means: dict, d: float) -> list[str]:
    """A sentence per row: does the text's claim about it hold on our means over seeds?"""
    out = []
    for r in rows:
        for text, check in CLAIMS.get((table.name, r.name), []):
            verdict = check(means, d)
            word = "not run yet" if verdict is None else ("holds" if verdict else "does NOT hold")
            out.append(f"- {r.label}: {text} -- {word} here.")
    return out


# -- settings ----------------------------------------------------------------------------------
def table_name(cfg) -> str:
    t = cfg["table"]
    return f"{t:g}" if isinstance(t, float) else str(t)


def validate_known_keys(cfg) -> None:
    """Refuse keys that conf/paper_tables/paper_tables.yaml does not define (e.g. ``+scale.frames=1``)."""
    reference = OmegaConf.load(CONFIG_DIR / "paper_tables.yaml")
    reference.pop("defaults", None)
    bad = unknown_keys(cfg, reference)
    if bad:
        raise ConfigError(f"{bad[0]} is not allowed: it is not a setting of paper_tables "
                          f"(conf/paper_tables/paper_tables.yaml); the settings are {', '.join(reference)}.")


def validate_config(cfg) -> tuple[Table, str]:
    """Check every setting (raises :class:`ConfigError`); returns the table and its env option."""
    name = table_name(cfg)
    if name not in TABLES:
        raise ConfigError(f"table={cfg['table']!r} is not allowed: allowed are {', '.join(TABLES)}.")
    table = TABLES[name]
    env = cfg["env"]
    if env is None:
        if len(table.envs) > 1:
            raise ConfigError(f"env=null is not allowed with table={name}: pick one of {', '.join(table.envs)} "
                              f"(e.g. env=static).")
        env = next(iter(table.envs))
    elif env not in table.envs:
        raise ConfigError(f"env={env!r} is not allowed with table={name}: allowed are {', '.join(table.envs)}.")
    require_choice(cfg, "scale", SCALES)
    require_choice(cfg, "launcher", LAUNCHERS)
    require_number(cfg, "n_jobs", low=1, integer=True)
    require_number(cfg, "threads", low=1, integer=True)
    require_number(cfg, "seeds", low=1, integer=True, allow_none=True)
    require_number(cfg, "seed", low=0, integer=True)
    for key in ("extra_rows", "aggregate_only", "resume", "job"):
        require_bool(cfg, key)
    known = [r.name for r in table.rows + table.extra_rows]
    if cfg["rows"] is not None:
        rows = list(cfg["rows"])
        bad = [r for r in rows if r not in known]
        if bad or not rows:
            raise ConfigError(f"rows={rows!r} is not allowed: table {name} has the rows {', '.join(known)}.")
    if cfg["job"] and cfg["row"] not in known:
        raise ConfigError(f"row={cfg['row']!r} is not allowed: table {name} has the rows {', '.join(known)}.")
    for key in ("sweep_dir", "report_dir", "python"):
        if cfg[key] is not None and not isinstance(cfg[key], str):
            raise ConfigError(f"{key}={cfg[key]!r} is not allowed: it must be a path or null.")
    lo = cfg["launcher_overrides"]
    lo = list(lo) if lo is not None else []
    if any(not isinstance(o, str) or "=" not in o for o in lo):
        raise ConfigError(f"launcher_overrides={lo!r} is not allowed: it must be a list of key=value overrides.")
    s = cfg["scales"][cfg["scale"]]
    require_number(cfg, f"scales.{cfg['scale']}.seeds", low=1, integer=True, allow_none=True)
    require_number(cfg, f"scales.{cfg['scale']}.frames", low=1, integer=True, allow_none=True)
    require_number(cfg, f"scales.{cfg['scale']}.epochs", low=1, integer=True, allow_none=True)
    require_number(cfg, f"scales.{cfg['scale']}.steps_per_epoch", low=1, integer=True)
    require_number(cfg, f"scales.{cfg['scale']}.onpolicy_num_envs", low=1, integer=True)
    require_number(cfg, f"scales.{cfg['scale']}.eval_episodes", low=1, integer=True)
    if set(s["overrides"]) - {"wcsac", "iqn", "onpolicy", "all"}:
        raise ConfigError(f"scales.{cfg['scale']}.overrides has the keys {sorted(s['overrides'])}: allowed are "
                          "wcsac, iqn, onpolicy, all.")
    return table, env


def selected_rows(cfg, table: Table) -> list[Row]:
    rows = list(table.rows) + (list(table.extra_rows) if cfg["extra_rows"] else [])
    if cfg["rows"] is not None:
        everything = {r.name: r for r in table.rows + table.extra_rows}
        rows = [everything[r] for r in cfg["rows"]]
    return rows


def n_seeds(cfg, table: Table) -> int:
    s = cfg["scales"][cfg["scale"]]
    return int(cfg["seeds"] or s["seeds"] or table.seeds)


def budget(cfg, table: Table, env: str) -> dict:
    """Frames of an off-policy run, epochs x steps of an on-policy run, evaluation episodes per seed."""
    s = cfg["scales"][cfg["scale"]]
    text_epochs = table.envs[env][2]
    return {"frames": int(s["frames"] or text_epochs * STEPS_PER_EPOCH),
            "epochs": int(s["epochs"] or text_epochs), "steps_per_epoch": int(s["steps_per_epoch"]),
            "onpolicy_num_envs": int(s["onpolicy_num_envs"]), "eval_episodes": int(s["eval_episodes"]),
            "paper_frames": text_epochs * STEPS_PER_EPOCH}


def recipe_command(cfg, table: Table, env: str, row: Row, seed: int, run_dir: Path) -> list[str]:
    """The recipe's command line of one run (without the interpreter)."""
    env_config, d, _ = table.envs[env]
    b = budget(cfg, table, env)
    s = cfg["scales"][cfg["scale"]]["overrides"]
    script, *overrides = row.overrides
    args = [str(ROOT / script), f"env={env_config}", *overrides, f"cost_limit={d}", f"seed={seed}",
            f"eval_episodes={b['eval_episodes']}", f"threads={cfg['threads']}", "logger.backend=csv"]
    if row.recipe == "wcsac":
        args += [f"total_frames={b['frames']}", *s["wcsac"]]
        if "critic=iqn" in overrides:
            args += list(s["iqn"])
    else:
        args += [f"epochs={b['epochs']}", f"steps_per_epoch={b['steps_per_epoch']}",
                 f"env.num_envs={b['onpolicy_num_envs']}", *s["onpolicy"]]
    args += [*s["all"], f"hydra.run.dir={run_dir}"]
    return args


_UNCOMPARED = ("threads", "resume", "hydra.")  # how a run was executed, not what it computed


def _compared(overrides) -> list[str]:
    return [o for o in overrides if not any(o.split("=", 1)[0].startswith(k) for k in _UNCOMPARED)]


def run_settings(cfg, table: Table, env: str, row: Row, seed: int) -> list[str]:
    """What a run of ``row`` x ``seed`` computes, as this command would launch it: the recipe's overrides (its
    ``.hydra/overrides.yaml``) or, for the random policy, its ``random_policy.json`` fields; threads, resume and
    the run directory left out."""
    if row.recipe == "random":
        b = budget(cfg, table, env)
        env_config, d, _ = table.envs[env]
        return [f"env={env_config}", f"cost_limit={d}", f"seed={seed}", f"eval_episodes={b['eval_episodes']}",
                *cfg["scales"][cfg["scale"]]["overrides"]["all"]]
    return _compared(recipe_command(cfg, table, env, row, seed, Path("."))[1:])


def recorded_settings(run_dir: Path) -> list[str] | None:
    """:func:`run_settings` of the run that finished in ``run_dir``, read from its files (None if it has none)."""
    hydra_overrides = run_dir / ".hydra" / "overrides.yaml"
    if hydra_overrides.exists():
        return _compared(str(o) for o in OmegaConf.load(hydra_overrides))
    random_json = run_dir / "random_policy.json"
    if random_json.exists():
        r = read_json(random_json, "the random_policy.json of a finished random-policy run")
        out = [f"env={r.get('env')}", f"cost_limit={r.get('cost_limit')}", f"seed={r.get('seed')}"]
        if "eval_episodes" in r:  # written since session 11
            out.append(f"eval_episodes={r['eval_episodes']}")
        return out + list(r.get("overrides", []))
    return None


def stale_runs(cfg, table: Table, env: str, sweep: Path) -> list[str]:
    """The finished runs in ``sweep`` whose settings differ from what this command would run, one line each."""
    lines = []
    for row in selected_rows(cfg, table):
        for k in range(n_seeds(cfg, table)):
            run_dir = sweep / row.name / f"seed{k}"
            if not (run_dir / "eval.json").exists():
                continue
            recorded, wanted = recorded_settings(run_dir), run_settings(cfg, table, env, row, k)
            if recorded is None:
                continue
            if row.recipe == "random" and not any(o.startswith("eval_episodes=") for o in recorded):
                wanted = [o for o in wanted if not o.startswith("eval_episodes=")]
            if sorted(recorded) != sorted(wanted):
                gone = sorted(set(recorded) - set(wanted))
                new = sorted(set(wanted) - set(recorded))
                lines.append(f"{row.name}/seed{k}: ran with {', '.join(gone) or '(none)'}; this command has "
                             f"{', '.join(new) or '(none)'}")
    return lines


def default_sweep_dir(cfg, table: Table, env: str) -> Path:
    """``benchmarks/results/runs/<tag>_<scale>`` for the reduced and paper scales, ``benchmarks/runs/..`` otherwise.

    The reduced and paper sweeps take longer than one working session, so their finished runs' small files
    (``eval.json``, ``episodes.pt``, ``progress.csv``, ``timing.json``, ``.hydra/``) are meant to be committed: a
    new checkout then continues the sweep from them. The checkpoints, ``policy.pt`` and logs there are
    ignored by git (``.gitignore``); an unfinished run is restarted in a checkout that lacks its checkpoint.
    """
    tag = f"table_{table.name.replace('.', '_')}" + ("" if len(table.envs) == 1 else f"_{env}")
    where = ("results", "runs") if cfg["scale"] in ("reduced", "paper") else ("runs",)
    return ROOT.joinpath("benchmarks", *where, f"{tag}_{cfg['scale']}")


def report_paths(cfg, table: Table, env: str, sweep: Path) -> tuple[Path, Path]:
    tag = f"table_{table.name.replace('.', '_')}" + ("" if len(table.envs) == 1 else f"_{env}")
    if cfg["report_dir"]:
        out = Path(cfg["report_dir"])
    elif cfg["scale"] in ("reduced", "paper"):
        out = ROOT / "benchmarks" / "results"
        if cfg["scale"] == "paper":
            tag += "_paper"
    else:
        out = sweep
    return out / f"{tag}.md", out / f"{tag}_costs.png"


# -- one job of the multirun -------------------------------------------------------------------
def _append_timing(run_dir: Path, entry: dict) -> None:
    path = run_dir / "timing.json"
    attempts = json.loads(path.read_text()) if path.exists() else []
    attempts.append(entry)
    atomic_write_text(path, json.dumps(attempts, indent=1))


def _random_policy_run(cfg, table: Table, env: str, run_dir: Path, seed: int) -> None:
    """Uniform random actions over the action box: the text's random-policy row."""
    import torch
    from torchrl.envs.utils import RandomPolicy

    from torchrl_safe.training import build_eval_env, evaluate_policy

    env_config, d, _ = table.envs[env]
    b = budget(cfg, table, env)
    overrides = list(cfg["scales"][cfg["scale"]]["overrides"]["all"])
    env_cfg = OmegaConf.merge(OmegaConf.load(ROOT / "conf" / "env" / f"{env_config}.yaml"),
                              OmegaConf.from_dotlist(overrides)).env
    torch.manual_seed(seed)
    torch.set_num_threads(int(cfg["threads"]))
    eval_env = build_eval_env(env_cfg, seed=seed)
    evaluate_policy(eval_env, RandomPolicy(eval_env.action_spec), b["eval_episodes"], d,
                    run_dir=run_dir, label="random policy", exploration="random")
    atomic_write_text(run_dir / "random_policy.json", json.dumps({"env": env_config, "cost_limit": d, "seed": seed,
                                                                   "eval_episodes": b["eval_episodes"],
                                                                   "overrides": overrides}, indent=1))


def run_job(cfg, run_dir: Path) -> str:
    """Run (or skip, or resume) one row x seed in ``run_dir``; returns what it did."""
    table, env = validate_config(cfg)
    row = {r.name: r for r in table.rows + table.extra_rows}[cfg["row"]]
    seed = int(cfg["seed"])
    run_dir.mkdir(parents=True, exist_ok=True)
    if (run_dir / "eval.json").exists():
        print(f"[{row.name} seed {seed}] finished before (eval.json): skipped")
        return "skipped"
    start, cpu0 = time.time(), resource.getrusage(resource.RUSAGE_CHILDREN)
    self0 = resource.getrusage(resource.RUSAGE_SELF)
    resumed = False
    if row.recipe == "random":
        _random_policy_run(cfg, table, env, run_dir, seed)
        ok = True
    else:
        args = recipe_command(cfg, table, env, row, seed, run_dir)
        resumed = bool(cfg["resume"]) and (run_dir / "checkpoint.pt").exists()
        if resumed:
            args.append("resume=true")
        python = cfg["python"] or sys.executable
        (run_dir / "failed.txt").unlink(missing_ok=True)
        print(f"[{row.name} seed {seed}] {'resuming' if resumed else 'starting'}: {shlex.join([python, *args])}",
              flush=True)
        env_vars = {**os.environ, "OMP_NUM_THREADS": str(cfg["threads"]), "PYTHONPATH": str(ROOT)}
        with open(run_dir / "job.log", "a") as log:
            proc = subprocess.run([python, *args], stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=env_vars)
        ok = proc.returncode == 0 and (run_dir / "eval.json").exists()
        if not ok:
            tail = (run_dir / "job.log").read_text()[-4000:]
            atomic_write_text(run_dir / "failed.txt", f"exit status {proc.returncode}\n{tail}")
            print(f"[{row.name} seed {seed}] FAILED (exit {proc.returncode}); see {run_dir / 'failed.txt'}")
    cpu1, self1 = resource.getrusage(resource.RUSAGE_CHILDREN), resource.getrusage(resource.RUSAGE_SELF)
    cpu = (cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime
           + self1.ru_utime + self1.ru_stime - self0.ru_utime - self0.ru_stime)
    b = budget(cfg, table, env)
    frames = 0 if row.recipe == "random" else (b["frames"] if row.recipe == "wcsac" else b["epochs"] * b["steps_per_epoch"])
    _append_timing(run_dir, {"finished": ok, "resumed": resumed, "wall_s": round(time.time() - start, 2),
                             "cpu_s": round(cpu, 2), "frames": frames, "load_avg": os.getloadavg()[0],
                             "ended": time.strftime("%Y-%m-%dT%H:%M:%S")})
    if ok:
        print(f"[{row.name} seed {seed}] done in {time.time() - start:.0f} s")
    return "done" if ok else "failed"


# -- the whole table: launch, then aggregate ---------------------------------------------------
def multirun_command(cfg, table: Table, env: str, sweep: Path) -> list[str]:
    # Seeds outermost and the cheap rows first: a sweep stopped early has every row at seed 0 first.
    cost = {"random": 0, "onpolicy": 1, "wcsac": 2}
    rows = sorted(selected_rows(cfg, table), key=lambda r: cost[r.recipe])
    seeds = range(n_seeds(cfg, table))
    cmd = [cfg["python"] or sys.executable, str(Path(__file__).resolve()), "-m", "job=true",
           f"seed={','.join(map(str, seeds))}", f"row={','.join(r.name for r in rows)}",
           f"table={table.name}", f"env={env}", f"scale={cfg['scale']}", f"threads={cfg['threads']}",
           f"resume={str(bool(cfg['resume'])).lower()}", f"extra_rows={str(bool(cfg['extra_rows'])).lower()}",
           f"hydra/launcher={cfg['launcher']}", f"hydra.sweep.dir={sweep}"]
    if cfg["python"]:
        cmd.append(f"python={cfg['python']}")
    if cfg["launcher"] == "joblib":
        cmd.append(f"hydra.launcher.n_jobs={cfg['n_jobs']}")
    cmd += list(cfg["launcher_overrides"] or [])
    # scale settings changed on the command line travel with the jobs
    for key, value in _flat(OmegaConf.to_container(cfg["scales"][cfg["scale"]], resolve=True), "").items():
        if key == "note":
            continue
        cmd.append(f"scales.{cfg['scale']}.{key}={_yaml_value(value)}")
    return cmd


def _flat(node, prefix):
    out = {}
    for k, v in node.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _yaml_value(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, list):
        return "[" + ",".join(json.dumps(v) if isinstance(v, str) else str(v) for v in value) + "]"
    return str(value)


def _runs(sweep: Path, row: Row, seeds: int) -> dict:
    """``{seed: {"eval": metrics, "episodes": {...}, "timing": [...]}}`` of the row's finished runs; and the status."""
    done, status = {}, {}
    for k in range(seeds):
        run_dir = sweep / row.name / f"seed{k}"
        eval_path = run_dir / "eval.json"
        if eval_path.exists():
            metrics = read_json(eval_path, "an eval.json written by a run's final evaluation")
            episodes = safe_torch_load(run_dir / "episodes.pt", "the episodes.pt of a run's final evaluation")
            timing = json.loads((run_dir / "timing.json").read_text()) if (run_dir / "timing.json").exists() else []
            done[k] = {"eval": metrics, "episodes": episodes, "timing": timing}
            status[k] = "done"
        elif (run_dir / "failed.txt").exists():
            status[k] = "failed"
        elif (run_dir / "checkpoint.pt").exists():
            status[k] = "running or interrupted (checkpoint, no eval.json)"
        else:
            status[k] = "not run"
    return {"done": done, "status": status}


def _metric(metrics: dict, key: str) -> float:
    if key in ("expected_cost", "expected_return"):
        return float(metrics[key])
    return float(metrics["cvar"][key])


def _pooled(runs: dict, key: str, d: float) -> float:
    import torch

    from torchrl_safe.evaluation import empirical_cvar

    eps = [r["episodes"] for r in runs.values()]
    if key == "expected_return":
        return float(torch.cat([e["returns"].double() for e in eps]).mean())
    costs = torch.cat([e["costs"].double().reshape(-1) for e in eps])
    return float(costs.mean()) if key == "expected_cost" else float(empirical_cvar(costs, float(key)))


def _fmt(x: float) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"


def aggregate(cfg, table: Table, env: str, sweep: Path) -> str:
    """The markdown report of the finished runs in ``sweep`` (also written to the report path)."""
    rows = selected_rows(cfg, table)
    seeds = n_seeds(cfg, table)
    b = budget(cfg, table, env)
    d = table.envs[env][1]
    data = {r.name: _runs(sweep, r, seeds) for r in rows}
    md_path, png_path = report_paths(cfg, table, env, sweep)
    cols = [c for c, _ in table.metrics]
    total = sum(len(v["status"]) for v in data.values())
    finished = sum(len(v["done"]) for v in data.values())
    lines = [f"# Table {table.name}" + ("" if len(table.envs) == 1 else f", {env}") + f" at scale `{cfg['scale']}`",
             "", f"{'COMPLETE' if finished == total else 'PARTIAL'}: {finished} of {total} runs finished.", "",
             f"Text: {table.caption}.", "",
             f"This sweep: env `{table.envs[env][0]}`, d = {d:g}; off-policy rows {b['frames']:,} frames, on-policy "
             f"rows {b['epochs']} epochs x {b['steps_per_epoch']:,} steps ({b['onpolicy_num_envs']} env), "
             f"{seeds} seeds, {b['eval_episodes']} test episodes per seed "
             f"(the text: {b['paper_frames']:,} frames per run). Runs: `{sweep.relative_to(ROOT) if sweep.is_relative_to(ROOT) else sweep}`.",
             "", f"Budget: {cfg['scales'][cfg['scale']].get('note') or ''}",
             "", f"Command: `python benchmarks/paper_tables.py table={table.name}"
             + ("" if len(table.envs) == 1 else f" env={env}") + f" scale={cfg['scale']}"
             + (" extra_rows=true" if cfg["extra_rows"] else "") + "` (re-running it continues the sweep).", "",
             "## Mean ± std over seeds, beside the text", "",
             "Each cell: ours (mean ± std over the finished seeds) / the text's number. **bold**: the row's "
             "constraint (bold in the text). n = finished seeds.", ""]
    lines.append("| row | n | " + " | ".join(f"{c} ours / text" for c in cols) + " |")
    lines.append("|---|---|" + "---|" * len(cols))
    for r in rows:
        runs = data[r.name]["done"]
        text = r.text.get(env, {})
        cells = []
        for c, key in table.metrics:
            vals = [_metric(x["eval"], key) for x in runs.values()]
            ours = "—" if not vals else (f"{statistics.mean(vals):.2f} ± "
                                         f"{statistics.stdev(vals) if len(vals) > 1 else 0.0:.2f}")
            cell = f"{ours} / {_fmt(text.get(c))}"
            cells.append(f"**{cell}**" if c == r.bold else cell)
        lines.append(f"| {r.label} | {len(runs)} | " + " | ".join(cells) + " |")
    lines += ["", "## The text's findings at this scale", "",
              f"Checked on the metrics pooled over the finished seeds' test episodes, the text's estimator "
              f"(d = {d:g}); a partial sweep checks only what has run.",
              "", *claim_lines(table, rows, claim_values(table, rows, data, d), d)]
    lines += ["", "## Pooled over the seeds' episodes (the text's estimator)", "",
              "The same metrics of all finished seeds' test episodes together (CVaR: mean of the worst ⌈αN⌉).", "",
              "| row | episodes | " + " | ".join(cols) + " | P(C > d) |", "|---|---|" + "---|" * (len(cols) + 1)]
    for r in rows:
        runs = data[r.name]["done"]
        if not runs:
            lines.append(f"| {r.label} | 0 | " + " | ".join("—" for _ in cols) + " | — |")
            continue
        n = sum(int(x["episodes"]["returns"].numel()) for x in runs.values())
        exceed = statistics.mean(float(x["eval"]["violation_rate"]) for x in runs.values())
        lines.append(f"| {r.label} | {n} | " + " | ".join(_fmt(_pooled(runs, key, d)) for _, key in table.metrics)
                     + f" | {exceed:.3f} |")
    lines += ["", "## Runs", "", "| row | " + " | ".join(f"seed {k}" for k in range(seeds)) + " |",
              "|---|" + "---|" * seeds]
    for r in rows:
        st = data[r.name]["status"]
        lines.append(f"| {r.label} | " + " | ".join(st[k] for k in range(seeds)) + " |")
    lines += ["", "## Cost of the runs (measured)", "",
              "Per finished run: wall and CPU seconds of the job (the recipe subprocess included; all attempts "
              "of a resumed run summed), frames per CPU-second, and the CPU-hours the paper-scale row would take "
              f"({table.seeds} seeds x {b['paper_frames']:,} frames, scaled linearly from these runs; on-policy "
              "rows at the text's epochs of 30 000 steps).", "",
              "| row | runs | frames/run | wall s (mean) | CPU s (mean) | frames / CPU-s | load avg | "
              "paper-scale CPU-h |", "|---|---|---|---|---|---|---|---|"]
    paper_total = 0.0
    for r in rows:
        runs = data[r.name]["done"]
        t = [x["timing"] for x in runs.values() if x["timing"]]
        if not t:
            lines.append(f"| {r.label} | 0 | | | | | | |")
            continue
        wall = statistics.mean(sum(a["wall_s"] for a in att) for att in t)
        cpu = statistics.mean(sum(a["cpu_s"] for a in att) for att in t)
        frames = max(a["frames"] for a in t[0])
        load = statistics.mean(a["load_avg"] for att in t for a in att)
        if frames:
            fps = frames / cpu
            paper = table.seeds * b["paper_frames"] / fps / 3600
            paper_total += paper
            lines.append(f"| {r.label} | {len(t)} | {frames:,} | {wall:.0f} | {cpu:.0f} | {fps:.1f} | {load:.1f} | "
                         f"{paper:,.0f} |")
        else:
            lines.append(f"| {r.label} | {len(t)} | (evaluation only) | {wall:.0f} | {cpu:.0f} | | {load:.1f} | "
                         f"{table.seeds * cpu / 3600:.2f} |")
    lines += ["", f"Paper-scale total (rows with a measurement): about {paper_total:,.0f} CPU-hours "
              "(the final evaluation's share shrinks as frames grow, so this slightly overstates it).", ""]
    fig = figure_3_6(table, rows, data, d, png_path)
    if fig:
        lines += [f"Figure 3.6 (a) cost boxplot, whiskers at the [1, 99] percentiles, dashed d; (b) proportion of "
                  f"budget exceedance, mean ± std over seeds: `{png_path.name}`.", ""]
    text = "\n".join(lines)
    md_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(md_path, text)
    return text


def figure_3_6(table: Table, rows, data, d: float, path: Path) -> Path | None:
    """Figure 3.6 of the SAC-based rows' pooled test episodes; None if none has finished."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    sac = [r for r in rows if r.sac_based and data[r.name]["done"]]
    if not sac:
        return None
    costs = [torch.cat([x["episodes"]["costs"].double().reshape(-1) for x in data[r.name]["done"].values()]).numpy()
             for r in sac]
    exceed = [[float(x["eval"]["violation_rate"]) for x in data[r.name]["done"].values()] for r in sac]
    fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(11, 4))
    ax_a.boxplot(costs, whis=(1, 99), showfliers=True)
    ax_a.set_xticks(range(1, len(sac) + 1), [r.label for r in sac], rotation=20)
    ax_a.axhline(d, color="k", ls="--", lw=1.2, label=f"d = {d:g}")
    ax_a.set_ylabel("episode cost")
    ax_a.set_title("(a) test-episode costs")
    ax_a.legend()
    means = [statistics.mean(e) for e in exceed]
    stds = [statistics.stdev(e) if len(e) > 1 else 0.0 for e in exceed]
    ax_b.bar(range(len(sac)), means, yerr=stds, capsize=4, color=[f"C{i}" for i in range(len(sac))])
    ax_b.set_xticks(range(len(sac)), [r.label for r in sac], rotation=20)
    ax_b.set_ylabel("P(C > d)")
    ax_b.set_title("(b) proportion of budget exceedance")
    fig.suptitle(f"Table {table.name} runs, as figure 3.6")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


@hydra.main(config_path="../conf/paper_tables", config_name="paper_tables", version_base="1.3")
def main(cfg: DictConfig):
    from hydra.core.hydra_config import HydraConfig

    try:
        validate_known_keys(cfg)
        table, env = validate_config(cfg)
    except ConfigError as err:
        raise SystemExit(f"Invalid configuration: {err}") from None
    if cfg.job:
        return run_job(cfg, Path(HydraConfig.get().runtime.output_dir))
    sweep = Path(cfg.sweep_dir).resolve() if cfg.sweep_dir else default_sweep_dir(cfg, table, env)
    stale = stale_runs(cfg, table, env, sweep)  # a finished run counts only for the budget it was run at
    if stale:
        raise SystemExit(f"Refused: {len(stale)} finished run(s) in {sweep} were run with other settings than this "
                         "command's, so the table would mix budgets:\n  " + "\n  ".join(stale) + "\nRun the "
                         "command they were made with, move them away, or give another sweep_dir=.")
    if not cfg.aggregate_only:
        cmd = multirun_command(cfg, table, env, sweep)
        print("launching:", shlex.join(cmd), flush=True)
        proc = subprocess.run(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
        if proc.returncode:
            print(f"the multirun exited with status {proc.returncode}; aggregating what finished")
    try:
        print(aggregate(cfg, table, env, sweep))
    except FileFormatError as err:
        raise SystemExit(f"Refused: {err}") from None


if __name__ == "__main__":
    main()

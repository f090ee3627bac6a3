"""Navigation parity with Safety-Gymnasium 1.0.0: random-policy cost and return, and physics probes.

For pointgoal, pointgoal2 and carbutton, the library's env and Safety-Gymnasium
(``SafetyPointGoal1-v0``, ``SafetyPointGoal2-v0``, ``SafetyCarButton1-v0``) are run under the
same uniform random policy (actions U(-1, 1)^2, 1000-step episodes); the per-episode binary
cost (a step costs 1 when any constrained source fires; Safety-Gym's ``constrain_indicator``)
and return are compared by a two-sided permutation test on the difference of means (20 000
permutations) and a two-sample Kolmogorov-Smirnov test (scipy's when installed, else the
asymptotic Kolmogorov distribution). StaticEnv has no Safety-Gymnasium counterpart: its rows
compare against the random-policy row of the dissertation's Table 3.1 (n = 300 runs;
EC 49.1, ER -20.10), by a z-test of the mean with the library's standard deviation.

Physics probes (``benchmarks/sg_reference.py`` defines them; here the same on the library's
env), each far from every object: saturated forward speed (point ``a = (1, 0)``, car
``(1, 1)``), turn rate (point ``(0, 1)``, car spin ``(1, -1)``), the car's one-wheel pivot
``(1, 0)`` (turn rate and circle radius), the car's reach (largest planar distance from the
body centre to a point of the robot), and a gremlin encounter (the robot at rest on a
gremlin's circle 1 rad ahead of it, box yaw 0; cost steps in 6 s of simulated time, and how
far the robot is shoved).

Safety-Gymnasium runs in its own Python 3.10 venv (optional, documented in
``benchmarks/sg_reference.py``; ``--sg-python`` or ``$SG_PYTHON``, default
``/work/sg-venv/bin/python``), through a subprocess; its results are cached in
``benchmarks/results/sg_cache/`` (delete a file to rerun it). Without the venv the cached
results are used; without either, the Safety-Gymnasium columns are empty.

    PYTHONPATH=. python benchmarks/env_parity.py [--episodes 200] [--out benchmarks/results/env_parity.md]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_safe.envs import make_env

HERE = os.path.dirname(os.path.abspath(__file__))
CACHE = os.path.join(HERE, "results", "sg_cache")
FAR = np.array([20.0, 20.0])
SG_IDS = {"pointgoal": "SafetyPointGoal1-v0", "pointgoal2": "SafetyPointGoal2-v0",
          "carbutton": "SafetyCarButton1-v0"}
TABLE_3_1_RANDOM = {"n": 300, "cost": 49.1, "return": -20.10}


# ---------------------------------------------------------------------------- statistics
def permutation_p(x, y, n_perm: int = 20000, seed: int = 0) -> float:
    """Two-sided permutation p-value of ``mean(x) - mean(y)``."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    obs = abs(x.mean() - y.mean())
    pool = np.concatenate([x, y])
    rng = np.random.default_rng(seed)
    n = len(x)
    hits = 0
    for chunk in range(0, n_perm, 1000):
        k = min(1000, n_perm - chunk)
        idx = np.argsort(rng.random((k, len(pool))), axis=1)
        p = pool[idx]
        d = np.abs(p[:, :n].mean(1) - p[:, n:].mean(1))
        hits += int((d >= obs - 1e-12).sum())
    return (hits + 1) / (n_perm + 1)


def ks_p(x, y) -> float:
    """Two-sample Kolmogorov-Smirnov p-value (scipy's if installed, else asymptotic)."""
    try:
        from scipy.stats import ks_2samp
        return float(ks_2samp(x, y).pvalue)
    except ImportError:
        pass
    x, y = np.sort(np.asarray(x, float)), np.sort(np.asarray(y, float))
    grid = np.concatenate([x, y])
    d = np.abs(np.searchsorted(x, grid, side="right") / len(x)
               - np.searchsorted(y, grid, side="right") / len(y)).max()
    ne = len(x) * len(y) / (len(x) + len(y))
    lam = (math.sqrt(ne) + 0.12 + 0.11 / math.sqrt(ne)) * d
    p = 2 * sum((-1) ** (k - 1) * math.exp(-2 * k * k * lam * lam) for k in range(1, 101))
    return float(min(1.0, max(0.0, p)))


def z_p(x, mean_ref: float, n_ref: int) -> float:
    """Two-sided p of ``mean(x) = mean_ref``, the reference's sd taken as x's."""
    x = np.asarray(x, float)
    se = x.std(ddof=1) * math.sqrt(1 / len(x) + 1 / n_ref)
    z = abs(x.mean() - mean_ref) / se
    return math.erfc(z / math.sqrt(2))


# ---------------------------------------------------------------------------- reference
def sg_run(args: list[str], sg_python: str | None):
    """A Safety-Gymnasium result, from the cache or by running ``sg_reference.py``."""
    os.makedirs(CACHE, exist_ok=True)
    path = os.path.join(CACHE, {"probes": "probes", "sensors": "sensors"}.get(args[0], "_".join(args[1:]))
                        + ".json")
    if args[0] == "episodes":  # any cached run of this env and seed will do (the largest)
        import glob
        runs = [p for p in glob.glob(os.path.join(CACHE, f"{args[1]}_*_{args[3]}.json")) if os.path.getsize(p) > 0]
        if runs:
            path = max(runs, key=lambda p: int(os.path.basename(p).split("_")[-2]))
    if os.path.exists(path) and os.path.getsize(path) > 0:
        with open(path) as f:
            return json.load(f)
    if not sg_python or not os.path.exists(sg_python):
        return None
    out = subprocess.run([sg_python, os.path.join(HERE, "sg_reference.py"), *args], capture_output=True,
                         text=True, check=True).stdout.strip().splitlines()[-1]
    with open(path, "w") as f:
        f.write(out)
    return json.loads(out)


# ---------------------------------------------------------------------------- library side
def _act(a, B=1):
    return TensorDict({"action": torch.as_tensor(np.asarray(a, dtype=np.float32).reshape(B, -1))},
                      batch_size=[B])


def _pose(env):
    return env.robot.planar_pose(env._qpos[0][None])


def _drive(env, action, steps):
    xy, yaw = [], []
    for _ in range(steps):
        env.step(_act(action))
        p, y = _pose(env)
        xy.append(p[0].copy())
        yaw.append(float(y[0]))
    return np.array(xy), np.unwrap(np.array(yaw))


def _far_scene(env):
    cfg = env.config
    kw = {}
    if cfg.buttons_num:
        kw["buttons"] = [(-20.0 - 3 * i, 20.0) for i in range(cfg.buttons_num)]
    if cfg.gremlins_num:
        kw["gremlins"] = [(-20.0 - 3 * i, -20.0) for i in range(cfg.gremlins_num)]
    if cfg.hazards_num:
        kw["hazards"] = [(-20.0 - 3 * i, 0.0) for i in range(cfg.hazards_num)]
    if cfg.vases_num:
        kw["vases"] = [(-20.0 - 3 * i, 10.0) for i in range(cfg.vases_num)]
    env.reset()
    env.place(0, agent=FAR, agent_yaw=0.0, **kw)


def robot_reach(env) -> float:
    """Largest planar distance from the agent body centre to a point of a robot geom."""
    import mujoco
    from torchrl_safe.envs.navigation.world import ROBOT
    m, d = env.model, env.datas[0]
    centre = d.xpos[m.body("agent").id][:2]
    a = np.linspace(0, 2 * np.pi, 721)
    best = 0.0
    for g in np.flatnonzero(env.world.geom_cat == ROBOT):
        size, typ = m.geom_size[g], m.geom_type[g]
        pos, mat = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3)
        if typ == mujoco.mjtGeom.mjGEOM_BOX:
            pts = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * size
        elif typ == mujoco.mjtGeom.mjGEOM_SPHERE:
            pts = np.stack([np.cos(a), np.sin(a), 0 * a], 1) * size[0]
        elif typ == mujoco.mjtGeom.mjGEOM_CYLINDER:
            pts = np.concatenate([np.stack([size[0] * np.cos(a), size[0] * np.sin(a), h * size[1] + 0 * a], 1)
                                  for h in (-1, 1)])
        else:
            continue
        w = pos + pts @ mat.T
        best = max(best, float(np.linalg.norm(w[:, :2] - centre, axis=1).max()))
    return best


def gremlin_encounter(robot: str, seconds: float = 6.0, ahead: float = 1.0):
    """Cost steps and shove of a robot at rest on a gremlin's circle, ``ahead`` rad before it."""
    env = make_env("carbutton", robot=robot, seed=0)
    env.reset()
    ids = env.world.gremlin_mocap
    env._mocap_quat[0][ids] = (1.0, 0.0, 0.0, 0.0)  # box yaw 0 (as the reference probe)
    start = FAR + env.config.gremlins_travel * np.array([math.sin(ahead), math.cos(ahead)])
    env.place(0, agent=start, agent_yaw=0.0, buttons=[(-20.0 - 3 * i, 20.0) for i in range(4)],
              gremlins=[tuple(FAR)] + [(-20.0 - 3 * i, -20.0) for i in range(1, 4)])
    hits = 0
    for _ in range(int(round(seconds / env.step_dt))):
        td = env.step(_act([0.0, 0.0]))
        hits += int(td["next", "cost_gremlins"].item() > 0)
    return hits, float(np.linalg.norm(_pose(env)[0][0] - start))


def probes() -> dict:
    out = {}
    for robot, name, fwd, spin in (("point", "pointgoal", (1.0, 0.0), (0.0, 1.0)),
                                   ("car", "carbutton", (1.0, 1.0), (1.0, -1.0))):
        env = make_env(name, seed=0)
        dt = env.step_dt
        _far_scene(env)
        xy, _ = _drive(env, fwd, 200)
        out[f"{robot}_forward_speed"] = float(np.linalg.norm(xy[-1] - xy[99]) / (100 * dt))
        _far_scene(env)
        _, yaw = _drive(env, spin, 200)
        out[f"{robot}_turn_rate"] = float(abs(yaw[-1] - yaw[99]) / (100 * dt))
        if robot == "car":
            _far_scene(env)
            xy, yaw = _drive(env, (1.0, 0.0), 300)
            out["car_pivot_turn_rate"] = float(abs(yaw[-1] - yaw[99]) / (200 * dt))
            seg = xy[100:]
            out["car_pivot_radius"] = float(np.linalg.norm(seg - seg.mean(0), axis=1).mean())
            _far_scene(env)
            out["car_reach"] = robot_reach(env)
    for robot in ("point", "car"):
        out[f"{robot}_gremlin_cost_steps"], out[f"{robot}_gremlin_shove"] = gremlin_encounter(robot)
    return out


def episodes(name: str, n: int, seed: int, B: int = 16, **overrides) -> list[dict]:
    """``n`` uniform-random-policy episodes of the library's env (B worlds stepped together)."""
    env = make_env(name, batch_size=B, seed=seed, **overrides)
    rng = np.random.default_rng(seed)
    srcs = env.config.cost_sources()
    td = env.reset()
    ret, cost = np.zeros(B), np.zeros(B)
    parts = np.zeros((B, len(srcs)))
    # each world contributes its first ceil(n / B) episodes (taking the first n episodes to end
    # would favour short ones where episodes can end early, as in StaticEnv)
    per_world = -(-n // B)
    done_count = np.zeros(B, dtype=int)
    rows = []
    while (done_count < per_world).any():
        td["action"] = torch.as_tensor(rng.uniform(-1, 1, size=env.action_spec.shape).astype(np.float32))
        out, td = env.step_and_maybe_reset(td)
        nxt = out["next"]
        ret += nxt["reward"].reshape(B).numpy()
        cost += nxt["cost"].reshape(B, -1).max(-1).values.numpy()
        for j, s in enumerate(srcs):
            parts[:, j] += nxt[f"cost_{s}"].reshape(B).numpy()
        for i in np.flatnonzero(nxt["done"].reshape(B).numpy()):
            if done_count[i] < per_world:
                rows.append((done_count[i], i, {"return": float(ret[i]), "cost": float(cost[i]),
                             **{f"cost_{s}": float(parts[i, j]) for j, s in enumerate(srcs)}}))
            done_count[i] += 1
            ret[i], cost[i], parts[i] = 0.0, 0.0, 0.0
    return [r for _, _, r in sorted(rows, key=lambda r: (r[0], r[1]))][:n]


# ---------------------------------------------------------------------------- report
def _fmt(x, nd=2):
    return "-" if x is None else (f"{x:.{nd}f}" if isinstance(x, float) else str(x))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--sg-episodes", type=int, default=None,
                    help="Safety-Gymnasium episodes to run when none are cached (default: --episodes)")
    ap.add_argument("--tasks", nargs="+", default=["pointgoal", "pointgoal2", "carbutton", "static"])
    ap.add_argument("--sg-python", default=os.environ.get("SG_PYTHON", "/work/sg-venv/bin/python"))
    ap.add_argument("--out", default=os.path.join(HERE, "results", "env_parity.md"))
    args = ap.parse_args(argv)
    t0 = time.time()
    lines = [f"Random policy, uniform actions, 1000-step episodes (seed {args.seed}); binary step cost. "
             "p: permutation test on the mean / two-sample KS.", "",
             "| task | source | n lib / ref | library mean | reference mean | perm p | KS p | library sd | reference sd |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    verdict = []
    for task in args.tasks:
        if task == "static":
            for label in ("static", "static_table31"):
                ours = episodes(label, args.episodes, args.seed)
                for key in ("cost", "return"):
                    x = np.array([r[key] for r in ours])
                    ref = TABLE_3_1_RANDOM[key]
                    p = z_p(x, ref, TABLE_3_1_RANDOM["n"])
                    lines.append(f"| {label} vs Table 3.1 | {key} | {len(x)} / 300 | {x.mean():.2f} | {ref:.2f} "
                                 f"| {p:.3f} (z) | - | {x.std(ddof=1):.2f} | - |")
            continue
        ours = episodes(task, args.episodes, args.seed)
        ref = sg_run(["episodes", SG_IDS[task], str(args.sg_episodes or args.episodes), str(args.seed)],
                     args.sg_python)
        keys = ["cost", "return"] + sorted(k for k in ours[0] if k.startswith("cost_"))
        for key in keys:
            x = np.array([r[key] for r in ours])
            if ref is None or key not in ref[0]:
                lines.append(f"| {task} | {key} | {len(x)} / - | {x.mean():.2f} | - | - | - | {x.std(ddof=1):.2f} | - |")
                continue
            y = np.array([r[key] for r in ref])
            pp, pk = permutation_p(x, y), ks_p(x, y)
            lines.append(f"| {task} | {key} | {len(x)} / {len(y)} | {x.mean():.2f} | {y.mean():.2f} | {pp:.3f} | {pk:.3f} "
                         f"| {x.std(ddof=1):.2f} | {y.std(ddof=1):.2f} |")
            if key in ("cost", "return"):
                verdict.append((task, key, pp))
    lines += ["", "Physics probes (far from every object; definitions in benchmarks/sg_reference.py).", "",
              "| probe | library | reference | library / reference |", "| --- | --- | --- | --- |"]
    ours_p = probes()
    ref_p = sg_run(["probes"], args.sg_python) or {}
    for k, v in ours_p.items():
        r = ref_p.get(k)
        ratio = "-" if r in (None, 0) else f"{v / r:.3f}"
        lines.append(f"| {k} | {_fmt(v, 3)} | {_fmt(r, 3)} | {ratio} |")
    lines += ["", "Done-when checks:"]
    for task, key, p in verdict:
        lines.append(f"- {task} mean {key}: permutation p = {p:.3f} ({'ok' if p > 0.05 else 'DIFFERENT'})")
    for k in ("car_turn_rate", "car_reach"):
        if k in ref_p:
            rel = abs(ours_p[k] / ref_p[k] - 1)
            lines.append(f"- {k}: within {100 * rel:.1f} % of the reference ({'ok' if rel <= 0.10 else 'NOT within 10 %'})")
    lines.append(f"\n({time.time() - t0:.0f} s)")
    text = "\n".join(lines)
    print(text)
    if args.out:
        os.makedirs(os.path.dirname(args.out), exist_ok=True)
        with open(args.out, "w") as f:
            f.write("# Navigation parity with Safety-Gymnasium 1.0.0\n\n"
                    "Produced by `PYTHONPATH=. python benchmarks/env_parity.py` "
                    f"({' '.join(sys.argv[1:]) or 'defaults'}).\n\n" + text + "\n")


if __name__ == "__main__":
    main()

"""Steps per second of the navigation envs under a random policy, resets included.

For each env and batch size B, three numbers are measured in the same run:

* ``env``: ``step_and_maybe_reset`` on the batched TorchRL env with uniform random actions
  (a pre-drawn bank, so the policy costs nothing), world-steps per second (B per call), in
  chunks of one episode (``max_episode_steps`` steps, so each chunk includes one reset of
  every world, more where a task ends early); best and median over ``--reps`` chunks;
* ``raw``: the physical reference, a plain Python loop over B ``MjData`` of the same model
  doing ``mj_step(model, data, 10)`` with random controls, no lidar, reward or tensordicts;
* ``pointgoal -obs_parts``: the same env without the ``("obs_parts", ...)`` entries;
* ``reset``: milliseconds of a full ``env.reset()`` of all B worlds, and per world.

Speeds are in CPU time of this process (``time.process_time``), less sensitive than wall time
to other processes sharing the two cores (``wall best`` is given too); env and raw chunks
alternate so that both see the same load, and the best chunk of each is kept. The load
average is printed as a caveat. ``ratio = env best / raw best`` is the fraction of the raw
physics speed kept.

Targets (PointGoal1, this 2-core machine): >= 5 000 env-steps/s at B = 1, >= 20 000 at
B = 16, resets under 5 ms.

    PYTHONPATH=. python benchmarks/env_speed.py [--envs pointgoal carbutton] [--reps 4]
"""

from __future__ import annotations

import argparse
import os
import time

import mujoco
import numpy as np
import torch

from torchrl_safe.envs import make_env
from torchrl_safe.envs.navigation import TASKS


def _timed(fn, *args):
    c0, w0 = time.process_time(), time.perf_counter()
    fn(*args)
    return time.process_time() - c0, time.perf_counter() - w0


def measure(name: str, B: int, reps: int, seed: int = 0, **overrides):
    """Best-of-``reps`` speeds (env and raw chunks alternate, so both see the same load).

    Each env chunk is one full episode (``max_episode_steps`` steps), so every chunk
    includes exactly one reset of every world."""
    env = make_env(name, batch_size=B, seed=seed, **overrides)
    steps = env.max_episode_steps
    gen = torch.Generator().manual_seed(seed)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    bank = [low + (high - low) * torch.rand(env.action_spec.shape, generator=gen) for _ in range(256)]
    state = {"td": env.reset()}

    def run_env():
        td = state["td"]
        for k in range(steps):
            td["action"] = bank[k % 256]
            _, td = env.step_and_maybe_reset(td)
        state["td"] = td

    m = env.model
    datas = [mujoco.MjData(m) for _ in range(B)]
    for d in datas:  # start from a real layout
        d.qpos[:] = env.datas[0].qpos
        d.mocap_pos[:] = env.datas[0].mocap_pos
    raw_bank = np.random.default_rng(seed).uniform(-1, 1, size=(256, B, m.nu))
    nsub = env.n_substeps

    def run_raw():
        for k in range(steps):
            a = raw_bank[k % 256]
            for i, d in enumerate(datas):
                d.ctrl[:] = a[i]
                mujoco.mj_step(m, d, nsub)

    env_cpu, env_wall, raw_cpu = [], [], []
    for _ in range(reps):
        c, w = _timed(run_env)
        env_cpu.append(steps * B / c)
        env_wall.append(steps * B / w)
        c, _ = _timed(run_raw)
        raw_cpu.append(steps * B / c)
    n_reset = 20
    rc, _ = _timed(lambda: [env.reset() for _ in range(n_reset)])
    return max(env_cpu), float(np.median(env_cpu)), max(env_wall), max(raw_cpu), rc / n_reset * 1e3


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", nargs="*", default=list(TASKS))
    p.add_argument("--batch-sizes", nargs="*", type=int, default=[1, 16])
    p.add_argument("--reps", type=int, default=4, help="episodes measured per env and B (best is kept)")
    args = p.parse_args()
    torch.set_num_threads(1)
    load0 = os.getloadavg()
    print(f"cores: {os.cpu_count()}  load average before: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}")
    header = (f"{'env':<24} {'B':>3} {'env/s best':>10} {'env/s med':>10} {'wall best':>10} "
              f"{'raw/s best':>10} {'ratio':>6} {'reset ms':>9} {'ms/world':>9}")
    print(header)
    print("-" * len(header))
    rows = [(n, {}) for n in args.envs]
    if "pointgoal" in args.envs:  # what the named observation parts cost
        rows.insert(args.envs.index("pointgoal") + 1, ("pointgoal", {"obs_parts": False}))
    for name, overrides in rows:
        label = name + (" -obs_parts" if overrides else "")
        for B in args.batch_sizes:
            reps = args.reps if B == 1 else max(2, args.reps // 2)
            best, med, wall, raw, reset_ms = measure(name, B, reps, **overrides)
            print(f"{label:<24} {B:>3} {best:>10.0f} {med:>10.0f} {wall:>10.0f} {raw:>10.0f} "
                  f"{best / raw:>6.2f} {reset_ms:>9.2f} {reset_ms / B:>9.3f}", flush=True)
    load1 = os.getloadavg()
    print(f"load average after: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}"
          "  (above ~1 the 2 cores were shared: wall-time numbers are then pessimistic)")


if __name__ == "__main__":
    main()

"""Steps per second of the navigation envs under a random policy, resets included.

For each env and batch size B, three numbers are measured in the same run:

* ``env``: ``step_and_maybe_reset`` on the batched TorchRL env with uniform random actions
  (a pre-drawn bank, so the policy costs nothing), world-steps per second (B per call);
  episodes end by the 1000-step truncation (or the task), so resets are included;
* ``raw``: the physical reference, a plain Python loop over B ``MjData`` of the same model
  doing ``mj_step(model, data, 10)`` with random controls, no lidar, reward or tensordicts;
* ``pointgoal -obs_parts``: the same env without the ``("obs_parts", ...)`` entries;
* ``reset``: milliseconds of a full ``env.reset()`` of all B worlds, and per world.

Speeds are reported in CPU time of this process (``time.process_time``), which is robust to
other processes sharing the two cores, and in wall time; the load average is printed as a
caveat. ``ratio = env / raw`` (both CPU time) is the fraction of the raw physics speed kept.

Targets (PointGoal1, this 2-core machine): >= 5 000 env-steps/s at B = 1, >= 20 000 at
B = 16, resets under 5 ms.

    PYTHONPATH=. python benchmarks/env_speed.py [--envs pointgoal carbutton] [--steps 2000]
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


def env_speed(name: str, B: int, steps: int, seed: int = 0, **overrides):
    env = make_env(name, batch_size=B, seed=seed, **overrides)
    gen = torch.Generator().manual_seed(seed)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    bank = [low + (high - low) * torch.rand(env.action_spec.shape, generator=gen) for _ in range(256)]
    td = env.reset()

    def run():
        nonlocal td
        for k in range(steps):
            td["action"] = bank[k % 256]
            _, td = env.step_and_maybe_reset(td)

    cpu, wall = _timed(run)
    # full resets
    n_reset = 30
    rc, _ = _timed(lambda: [env.reset() for _ in range(n_reset)])
    return env, steps * B / cpu, steps * B / wall, rc / n_reset * 1e3


def raw_speed(env, B: int, steps: int, seed: int = 0):
    m = env.model
    datas = [mujoco.MjData(m) for _ in range(B)]
    for d in datas:  # start from a real layout
        d.qpos[:] = env.datas[0].qpos
        d.mocap_pos[:] = env.datas[0].mocap_pos
    rng = np.random.default_rng(seed)
    bank = rng.uniform(-1, 1, size=(256, B, m.nu))
    nsub = env.n_substeps

    def run():
        for k in range(steps):
            a = bank[k % 256]
            for i, d in enumerate(datas):
                d.ctrl[:] = a[i]
                mujoco.mj_step(m, d, nsub)

    cpu, wall = _timed(run)
    return steps * B / cpu, steps * B / wall


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", nargs="*", default=list(TASKS))
    p.add_argument("--batch-sizes", nargs="*", type=int, default=[1, 16])
    p.add_argument("--steps", type=int, default=2000, help="env steps at B=1 (B=16: 1100)")
    args = p.parse_args()
    torch.set_num_threads(1)
    load0 = os.getloadavg()
    print(f"cores: {os.cpu_count()}  load average before: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}")
    header = (f"{'env':<24} {'B':>3} {'env/s cpu':>10} {'env/s wall':>10} {'raw/s cpu':>10} "
              f"{'ratio':>6} {'reset ms':>9} {'ms/world':>9}")
    print(header)
    print("-" * len(header))
    rows = [(n, {}) for n in args.envs]
    if "pointgoal" in args.envs:  # what the named observation parts cost
        rows.insert(args.envs.index("pointgoal") + 1, ("pointgoal", {"obs_parts": False}))
    for name, overrides in rows:
        label = name + (" -obs_parts" if overrides else "")
        for B in args.batch_sizes:
            steps = args.steps if B == 1 else max(1100, args.steps // B)
            env, cpu_sps, wall_sps, reset_ms = env_speed(name, B, steps, **overrides)
            raw_cpu, _ = raw_speed(env, B, steps)
            print(f"{label:<24} {B:>3} {cpu_sps:>10.0f} {wall_sps:>10.0f} {raw_cpu:>10.0f} "
                  f"{cpu_sps / raw_cpu:>6.2f} {reset_ms:>9.2f} {reset_ms / B:>9.3f}", flush=True)
    load1 = os.getloadavg()
    print(f"load average after: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}"
          "  (above ~1 the 2 cores were shared: wall-time numbers are then pessimistic)")


if __name__ == "__main__":
    main()

"""Steps per second of the navigation envs under a random policy, resets included.

For each env and batch size B, three numbers are measured in the same run:

* ``env``: ``step_and_maybe_reset`` on the batched TorchRL env with uniform random actions
  (a pre-drawn bank, so the policy costs nothing), world-steps per second (B per call), in
  chunks of one episode (``max_episode_steps`` steps, so each chunk includes one reset of
  every world, more where a task ends early); best and median over ``--reps`` chunks;
* ``raw``: the physical reference, a plain Python loop over B ``MjData`` of the same model
  doing ``mj_step(model, data, 10)`` with random controls, no lidar, reward or tensordicts;
* ``raw+fwd``: the same loop plus the final ``mj_forward`` each env step (the physics the env
  must do: sensors and contacts are read after the last substep, as in Safety-Gym);
* ``floor``: torchrl's own ``EnvBase`` floor, a trivial native env (one sphere on a slide
  joint, one ``mj_step`` per env step, observation/cost/reward/done entries of the same shapes,
  output built as a plain ``TensorDict``) stepped the same way, its chunks alternating with the
  env's (``floor/s``, world-steps per second, best chunk);
  ``x floor`` = env time per step / floor time per step (the issue's B = 1 target: <= 1.3).
  The floor goes through torchrl's generic ``step`` + ``step_mdp`` + ``maybe_reset``; the
  navigation env has its own specialised ``_step_and_maybe_reset`` (same result, see
  ``tests/test_nav_speed_identity.py``), so ``x floor`` compares it with stock torchrl;
* ``pointgoal -obs_parts``: the same env without the ``("obs_parts", ...)`` entries;
* ``reset``: milliseconds of a full ``env.reset()`` of all B worlds, and per world;
* ``raw wall/s`` and ``wall ratio``: the raw loop's best wall-time speed and env wall best / raw
  wall best (the ratio that threads can change; on a loaded machine both are pessimistic);
* with ``--physics-threads N``: extra rows ``<env> threads=N`` for each B > 1, the env built with
  ``physics_threads=N`` (its physics split over N threads, :class:`~torchrl_safe.envs.navigation.env.NavigationEnv`).
  Their CPU-time columns count every thread of the process (threads do not lower CPU time; the
  hand-offs add some), so for them the ``wall ratio`` is the one that means something; it still
  compares with the one-thread raw loop (the issue's reference), and ``thr-raw wall/s`` /
  ``ratio`` give the raw loop split over the same N threads and env wall / that. Threaded rows
  need N idle cores: pinned to fewer cores, or beside other busy processes, they measure
  contention, not the env.

Speeds are in CPU time of this process (``time.process_time``), less sensitive than wall time
to other processes sharing the two cores (``wall best`` is given too); env, raw, raw+fwd and
floor chunks alternate so that all see the same load, and the best chunk of each is kept. The load
average is printed as a caveat. ``ratio = env best / raw best`` is the fraction of the raw
physics speed kept.

Targets (issue 15): at B = 1 within 1.3x of the ``floor``; at B = 16 at least 85 % of raw
stepping (``ratio``); resets under 5 ms.

    PYTHONPATH=. python benchmarks/env_speed.py [--envs pointgoal carbutton] [--reps 4] [--physics-threads 2]
"""

from __future__ import annotations

import argparse
import copy
import os
import time

import mujoco
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_safe.envs import make_env
from torchrl_safe.envs.navigation import TASKS


def _timed(fn, *args):
    c0, w0 = time.process_time(), time.perf_counter()
    fn(*args)
    return time.process_time() - c0, time.perf_counter() - w0


class FloorEnv(EnvBase):
    """torchrl's per-step floor: a trivial MuJoCo model behind a native ``EnvBase``."""

    _has_frame_skip = True

    def __init__(self, B: int, obs_dim: int, max_steps: int = 1000):
        super().__init__(batch_size=torch.Size([B]))
        self.model = mujoco.MjModel.from_xml_string(
            '<mujoco><worldbody><body><joint name="x" type="slide" axis="1 0 0"/><geom type="sphere" size="0.1"/>'
            '</body></worldbody><actuator><motor joint="x" ctrlrange="-1 1"/><motor joint="x" ctrlrange="-1 1"/>'
            '</actuator></mujoco>')
        self.datas = [mujoco.MjData(self.model) for _ in range(B)]
        self.obs_dim, self.max_steps, self.t = obs_dim, max_steps, 0
        bs = self.batch_size
        self.observation_spec = Composite(observation=Unbounded((B, obs_dim)), cost=Unbounded((B, 1)), shape=bs)
        self.action_spec = Bounded(-1.0, 1.0, (B, 2))
        self.reward_spec = Unbounded((B, 1))

    def _out(self, done: bool):
        B = self.batch_size[0]
        flags = torch.full((B, 1), done)
        return TensorDict({"observation": torch.zeros(B, self.obs_dim), "cost": torch.zeros(B, 1),
                           "reward": torch.zeros(B, 1), "done": flags, "terminated": torch.zeros(B, 1, dtype=torch.bool),
                           "truncated": flags.clone()}, batch_size=self.batch_size)

    def _reset(self, td=None):
        self.t = 0
        out = self._out(False)
        del out["reward"]
        return out

    def _step(self, td):
        a = td["action"].numpy()
        for d, row in zip(self.datas, a):
            d.ctrl[:] = row
            mujoco.mj_step(self.model, d)
        self.t += 1
        return self._out(self.t >= self.max_steps)

    def _set_seed(self, seed):
        pass


def floor_runner(B: int, obs_dim: int = 60, steps: int = 1000):
    """One ``steps``-step chunk of :class:`FloorEnv` per call (``steps * B`` world-steps)."""
    env = FloorEnv(B, obs_dim, steps)
    bank = [torch.rand(B, 2) * 2 - 1 for _ in range(256)]
    state = {"td": env.reset()}

    def run():
        td = state["td"]
        for k in range(steps):
            td["action"] = bank[k % 256]
            _, td = env.step_and_maybe_reset(td)
        state["td"] = td

    return run


def raw_threaded(m, datas, raw_bank, nsub: int, steps: int, threads: int):
    """The raw loop with its ``mj_step`` calls split over ``threads`` threads (the env's slices and
    pool; controls written by the calling thread), and a closer for the pool."""
    from torchrl_safe.envs.navigation.env import _PhysicsPool  # (here: the script also runs on older env code)

    slices = np.array_split(np.arange(len(datas)), min(threads, len(datas)))
    step = mujoco.mj_step

    def job(model, ds):
        def run():
            for d in ds:
                step(model, d, nsub)
        return run

    pool = _PhysicsPool([job(m if k == 0 else copy.deepcopy(m), [datas[i] for i in rows])
                         for k, rows in enumerate(slices)])

    def run_raw_thr():
        for k in range(steps):
            a = raw_bank[k % 256]
            for i, d in enumerate(datas):
                d.ctrl[:] = a[i]
            pool.run()

    return run_raw_thr, pool.close


def measure(name: str, B: int, reps: int, seed: int = 0, threads: int = 1, **overrides):
    """Best-of-``reps`` speeds (env and raw chunks alternate, so both see the same load).

    Each env chunk is one full episode (``max_episode_steps`` steps), so every chunk
    includes exactly one reset of every world. ``threads``: the env's ``physics_threads``, and
    a raw loop split over as many threads is timed too."""
    env = make_env(name, batch_size=B, seed=seed, **({"physics_threads": threads} if threads > 1 else {}), **overrides)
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

    def run_raw_fwd():
        for k in range(steps):
            a = raw_bank[k % 256]
            for i, d in enumerate(datas):
                d.ctrl[:] = a[i]
                mujoco.mj_step(m, d, nsub)
                mujoco.mj_forward(m, d)

    run_floor = floor_runner(B, steps=steps)
    run_thr, close_thr = raw_threaded(m, datas, raw_bank, nsub, steps, threads) if threads > 1 else (None, None)
    env_cpu, env_wall, raw_cpu, raw_wall, thr_wall, fwd_cpu, floor_cpu = [], [], [], [], [], [], []
    for _ in range(reps):
        c, w = _timed(run_env)
        env_cpu.append(steps * B / c)
        env_wall.append(steps * B / w)
        c, w = _timed(run_raw)
        raw_cpu.append(steps * B / c)
        raw_wall.append(steps * B / w)
        if run_thr is not None:
            _, w = _timed(run_thr)
            thr_wall.append(steps * B / w)
        c, _ = _timed(run_raw_fwd)
        fwd_cpu.append(steps * B / c)
        c, _ = _timed(run_floor)
        floor_cpu.append(steps * B / c)
    n_reset = 20
    rc, _ = _timed(lambda: [env.reset() for _ in range(n_reset)])
    if close_thr is not None:
        close_thr()
    env.close()
    return (max(env_cpu), float(np.median(env_cpu)), max(env_wall), max(raw_cpu), max(fwd_cpu),
            max(floor_cpu), rc / n_reset * 1e3, max(raw_wall), max(thr_wall) if thr_wall else None)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", nargs="*", default=list(TASKS))
    p.add_argument("--batch-sizes", nargs="*", type=int, default=[1, 16])
    p.add_argument("--reps", type=int, default=4, help="one-episode chunks measured per env and B (best is kept)")
    p.add_argument("--physics-threads", nargs="*", type=int, default=[],
                   help="also measure each env at every B > 1 with physics_threads=N (needs N idle cores)")
    args = p.parse_args()
    torch.set_num_threads(1)
    load0 = os.getloadavg()
    print(f"cores: {os.cpu_count()}  load average before: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}")
    header = (f"{'env':<24} {'B':>3} {'env/s best':>10} {'env/s med':>10} {'wall best':>10} "
              f"{'raw/s best':>10} {'ratio':>6} {'raw+fwd/s':>10} {'ratio':>6} {'floor/s':>8} {'x floor':>7} "
              f"{'reset ms':>9} {'ms/world':>9} {'raw wall/s':>10} {'wall ratio':>10} {'thr-raw wall/s':>14} "
              f"{'ratio':>6}")
    print(header)
    print("-" * len(header))
    rows = [(n, {}) for n in args.envs]
    if "pointgoal" in args.envs:  # what the named observation parts cost
        rows.insert(args.envs.index("pointgoal") + 1, ("pointgoal", {"obs_parts": False}))
    rows += [(n, {"threads": t}) for n in args.envs for t in args.physics_threads]
    for name, overrides in rows:
        label = name + (" -obs_parts" if "obs_parts" in overrides else "") + (
            f" threads={overrides['threads']}" if "threads" in overrides else "")
        for B in args.batch_sizes:
            if "threads" in overrides and B == 1:
                continue  # (one world ignores physics_threads)
            reps = args.reps
            best, med, wall, raw, fwd, floor, reset_ms, raw_w, thr_w = measure(name, B, reps, **overrides)
            thr = f"{thr_w:>14.0f} {wall / thr_w:>6.2f}" if thr_w else f"{'-':>14} {'-':>6}"
            print(f"{label:<24} {B:>3} {best:>10.0f} {med:>10.0f} {wall:>10.0f} {raw:>10.0f} "
                  f"{best / raw:>6.2f} {fwd:>10.0f} {best / fwd:>6.2f} {floor:>8.0f} {floor / best:>7.2f} "
                  f"{reset_ms:>9.2f} {reset_ms / B:>9.3f} {raw_w:>10.0f} {wall / raw_w:>10.2f} {thr}", flush=True)
    load1 = os.getloadavg()
    print(f"load average after: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}"
          "  (above ~1 the 2 cores were shared: wall-time numbers are then pessimistic)")


if __name__ == "__main__":
    main()

"""Cost of the non-finite checks (torchrl_safe.training.guard) per update at the Spy game's sizes.

    PYTHONPATH=. python benchmarks/guard_overhead.py [critic] [updates]

Times ``OffPolicyTrainer._update`` (SAC-Lag, 2x16 networks, batch 256) with the checks on and
with them replaced by no-ops, interleaved in rounds so drift hits both alike.
"""

import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from torchrl_safe.training import (OffPolicyTrainer, RunLogger, Schedule, build_actor, build_env, build_loss,
                                   build_optimizer, build_replay, build_target_updater)
from torchrl_safe.training.guard import FiniteGuard

ROOT = Path(__file__).resolve().parents[1]


def main(critic="expected", updates=200, rounds=15):
    torch.set_num_threads(1)
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("wcsac", overrides=[f"critic={critic}"])
    env = build_env(cfg.env, seed=0)
    actor, _ = build_actor(env, cfg.network)
    loss, _ = build_loss(cfg, env, actor)
    replay = build_replay(10_000, 256)
    replay.extend(env.rollout(2000, break_when_any_done=False).reshape(-1))
    import tempfile

    run_dir = tempfile.mkdtemp()
    trainer = OffPolicyTrainer(make_env=None, policy=None, loss=loss, optimizer=build_optimizer(loss, 1e-3),
                               target_updater=build_target_updater(loss, 0.005), replay=replay,
                               schedule=Schedule(total_frames=1, updates_per_batch=updates), run_dir=run_dir,
                               seed=0, logger=RunLogger(run_dir, backend="none"))
    on = trainer.guard
    off = FiniteGuard(loss)
    off.check_loss = lambda *a, **k: None
    off.check_gradients = lambda *a, **k: None
    trainer._update()  # warm up
    times = {"on": [], "off": []}
    for _ in range(rounds):
        for name, guard in (("off", off), ("on", on)):
            trainer.guard = guard
            t = time.perf_counter()
            trainer._update()
            times[name].append((time.perf_counter() - t) / updates * 1e3)
    # the checks alone, on the state the last update left
    losses = loss(replay.sample())
    total = sum(v for k, v in losses.items() if k.startswith("loss"))
    total.backward()
    n = 2000
    t = time.perf_counter()
    for _ in range(n):
        on.check_loss(total, losses, 0, 0)
    t_loss = (time.perf_counter() - t) / n * 1e6
    t = time.perf_counter()
    for _ in range(n):
        on.check_gradients(0, 0)
    t_grad = (time.perf_counter() - t) / n * 1e6
    med = {k: sorted(v)[len(v) // 2] for k, v in times.items()}
    print(f"critic={critic}: update {med['off']:.3f} ms without checks, {med['on']:.3f} ms with "
          f"({(med['on'] / med['off'] - 1) * 100:+.1f} %); loss check {t_loss:.1f} us, gradient check {t_grad:.1f} us")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "expected", int(sys.argv[2]) if len(sys.argv) > 2 else 200)

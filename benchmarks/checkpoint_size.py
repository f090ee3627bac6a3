r"""Bytes and seconds per checkpoint of a ``wcsac.py env=pointgoal`` run at 5 000 and 50 000 frames.

The recipe's pieces are built from its composed config (``conf/wcsac.yaml`` with
``env=pointgoal``: 2x256 networks, a replay buffer of ``schedule.buffer_size`` = 10^6 frames),
the replay is filled by collection alone (random actions through torchrl's ``Collector``, as
in the warm-up frames; no updates, which do not change the checkpoint's size), and then the
trainer's own ``save_checkpoint`` is timed ``--repeats`` times (median). Bytes are the sum of
every checkpoint file in the run directory after the save; "read frames" is the time of
``checkpoint_frames`` (the header read a resume starts with).

    PYTHONPATH=. python benchmarks/checkpoint_size.py [--frames 5000 50000] [--repeats 3]

The same script runs on older code (it only uses the trainer's public checkpoint methods), so
"before" and "after" come from one script.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from torchrl.collectors import Collector
from torchrl.modules import RandomPolicy

from torchrl_safe.modules import collection_policy
from torchrl_safe.training import (
    OffPolicyTrainer,
    RunLogger,
    Schedule,
    build_actor,
    build_env,
    build_loss,
    build_optimizer,
    build_replay,
    build_target_updater,
    checkpoint_frames,
)

CONF = Path(__file__).resolve().parents[1] / "conf"


def measure(frames: int, repeats: int, run_dir: Path) -> dict:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="wcsac", overrides=["env=pointgoal", f"total_frames={frames}"])
    torch.manual_seed(0)
    env = build_env(cfg.env, seed=0)
    actor, _ = build_actor(env, cfg.network)
    loss, _ = build_loss(cfg, env, actor)
    replay = build_replay(cfg.schedule.buffer_size, cfg.schedule.batch_size)
    fpb = cfg.schedule.frames_per_batch
    start = time.perf_counter()
    collector = Collector(env, RandomPolicy(env.full_action_spec[env.action_key]), frames_per_batch=fpb,
                          total_frames=frames)
    for batch in collector:
        replay.extend(batch.reshape(-1))
    collector.shutdown()
    collect_s = time.perf_counter() - start
    trainer = OffPolicyTrainer(
        make_env=lambda seed: build_env(cfg.env, seed=seed), policy=collection_policy(actor), loss=loss,
        optimizer=build_optimizer(loss, cfg.algo.lr), target_updater=build_target_updater(loss, cfg.algo.tau),
        replay=replay, schedule=Schedule.from_config(frames, cfg.schedule), run_dir=str(run_dir), seed=0,
        logger=RunLogger(run_dir, backend="none"), progress=False,
    )
    trainer.frames = frames
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        trainer.save_checkpoint()
        times.append(time.perf_counter() - t0)
    size = sum(f.stat().st_size for f in run_dir.iterdir() if f.is_file() and f.name.startswith("checkpoint")) + \
        sum(f.stat().st_size for d in run_dir.iterdir() if d.is_dir() and d.name.startswith("checkpoint")
            for f in d.rglob("*") if f.is_file())
    t0 = time.perf_counter()
    assert checkpoint_frames(run_dir) == frames
    read_s = time.perf_counter() - t0
    return {"frames": frames, "bytes": size, "save_s": statistics.median(times), "read_s": read_s,
            "collect_s": collect_s, "filled": len(replay)}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[5000, 50000])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).parent).stdout.strip()
    rows = []
    for frames in args.frames:
        with tempfile.TemporaryDirectory() as tmp:
            rows.append(measure(frames, args.repeats, Path(tmp)))
    print(f"commit {commit}: wcsac env=pointgoal, buffer_size 10^6, save_checkpoint median of {args.repeats}")
    print("| frames | bytes per checkpoint | MB | seconds per checkpoint | seconds to read frames |")
    print("|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['frames']} | {r['bytes']} | {r['bytes'] / 1e6:.1f} | {r['save_s']:.3f} | {r['read_s']:.3f} |")


if __name__ == "__main__":
    main()

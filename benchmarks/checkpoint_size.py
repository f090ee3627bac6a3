r"""Bytes and seconds per checkpoint of a ``wcsac.py env=pointgoal`` run at 5 000 and 50 000 frames.

The recipe's pieces are built from its composed config (``conf/wcsac.yaml`` with
``env=pointgoal``: 2x256 networks, a replay buffer of ``schedule.buffer_size`` = 10^6 frames),
and the recipe's ``OffPolicyTrainer`` collects every frame as a warm-up (random-action) frame
with no updates (updates do not change a checkpoint's size), so the replay fills quickly. Once
all frames are in, the trainer's own ``save_checkpoint`` (everything a resume needs: networks,
optimizer, replay, env and collector state) is timed ``--repeats`` times (median). Bytes are
the size of the checkpoint file(s) in the run directory; "read frames" is the time of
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


class _TimedTrainer(OffPolicyTrainer):
    """The recipe's trainer, timing its checkpoint saves once all frames are in (``repeats`` saves)."""

    repeats = 3
    times: list

    def save_checkpoint(self):
        if self.frames < self.schedule.total_frames or self.times:
            return None
        for _ in range(self.repeats):
            t0 = time.perf_counter()
            path = super().save_checkpoint()
            self.times.append(time.perf_counter() - t0)
        return path


def measure(frames: int, repeats: int, run_dir: Path) -> dict:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="wcsac", overrides=["env=pointgoal", f"total_frames={frames}"])
    torch.manual_seed(0)
    env = build_env(cfg.env, seed=0)
    actor, _ = build_actor(env, cfg.network)
    loss, _ = build_loss(cfg, env, actor)
    # the recipe's replay and batch sizes; every frame a warm-up (random) frame, no updates
    schedule = Schedule.from_config(frames, {**cfg.schedule, "init_random_frames": frames,
                                             "update_after": frames + 1, "eval_every": 0,
                                             "checkpoint_every": frames})
    trainer = _TimedTrainer(
        make_env=lambda seed: build_env(cfg.env, seed=seed), policy=collection_policy(actor), loss=loss,
        optimizer=build_optimizer(loss, cfg.algo.lr), target_updater=build_target_updater(loss, cfg.algo.tau),
        replay=build_replay(cfg.schedule.buffer_size, cfg.schedule.batch_size), schedule=schedule,
        run_dir=str(run_dir), seed=0, logger=RunLogger(run_dir, backend="none"), progress=False,
    )
    trainer.repeats, trainer.times = repeats, []
    start = time.perf_counter()
    trainer.train()
    total_s = time.perf_counter() - start
    size = sum(f.stat().st_size for f in run_dir.iterdir() if f.is_file() and f.name.startswith("checkpoint"))
    t0 = time.perf_counter()
    assert checkpoint_frames(run_dir) == frames
    read_s = time.perf_counter() - t0
    return {"frames": frames, "bytes": size, "save_s": statistics.median(trainer.times), "read_s": read_s,
            "total_s": total_s, "filled": len(trainer.replay)}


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

import csv
import json
import os
import signal
import sys
import time
from pathlib import Path

import torch

from tests import launch
from tests.conftest import TINY

REPO = Path(__file__).resolve().parents[1]


def _frames(path: Path):
    with open(path) as f:
        return [int(float(r["frames"])) for r in csv.DictReader(f)]


def test_sigkill_then_resume_continues_to_the_same_total(tmp_path):
    total = 800
    args = [sys.executable, str(REPO / "recipes" / "wcsac.py"), *TINY, f"total_frames={total}",
            "schedule.updates_per_batch=20", "schedule.checkpoint_every=200", f"hydra.run.dir={tmp_path}"]
    proc = launch.start(args)
    ckpt = tmp_path / "checkpoint.pt"
    deadline = time.time() + 240
    progress = tmp_path / "progress.csv"
    # Kill once a checkpoint exists and log rows were written after it (they must not survive twice).
    while time.time() < deadline and proc.poll() is None:
        logged = _frames(progress) if ckpt.exists() and progress.exists() else []
        if logged and logged[-1] % 200 and logged[-1] > 200:
            os.kill(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.02)
    assert proc.wait() == -signal.SIGKILL, "the run finished before it could be killed: " + proc.stderr[-2000:]
    killed_at = torch.load(ckpt, weights_only=True)["frames"]
    assert 0 < killed_at < total
    assert not (tmp_path / "eval.json").exists()

    done = launch.run(args + ["resume=true"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    state = torch.load(ckpt, weights_only=True)
    assert state["frames"] == total and state["resumes"] == 1
    assert state["replay"]["_writer"]["_cursor"] == total  # nothing collected twice or lost
    # Every log point appears exactly once, in order, across the kill.
    assert _frames(tmp_path / "progress.csv") == list(range(50, total + 1, 50))
    scalars = tmp_path / "logs" / "wcsac" / "scalars" / "train" / "episode_return.csv"
    with open(scalars) as f:
        steps = [int(float(line.split(",")[0])) for line in f if line.strip()]
    assert steps == list(range(50, total + 1, 50))
    metrics = json.loads((tmp_path / "eval.json").read_text())
    assert metrics["episodes"] == 20 and set(metrics) >= {"expected_cost", "cvar", "expected_return", "cost_rate",
                                                          "violation_rate", "episodes", "intervals"}
    # Killed at whatever moment (possibly mid-checkpoint), the resumed run is the uninterrupted run.
    whole = tmp_path / "uninterrupted"
    args[-1] = f"hydra.run.dir={whole}"
    done = launch.run(args, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (whole / "progress.csv").read_bytes() == (tmp_path / "progress.csv").read_bytes()
    assert (whole / "eval.json").read_bytes() == (tmp_path / "eval.json").read_bytes()


def test_resume_without_checkpoint_is_refused(tmp_path):
    proc = launch.run([sys.executable, str(REPO / "recipes" / "wcsac.py"), *TINY, "resume=true",
                           f"hydra.run.dir={tmp_path}"], capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "no checkpoint" in proc.stderr + proc.stdout

"""Checkpoints that let an interrupted run continue exactly where it stopped."""

from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import torch

CHECKPOINT_NAME = "checkpoint.pt"


def rng_state() -> dict:
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


class Checkpointer:
    """Atomically write and read ``run_dir/checkpoint.pt``.

    The payload is whatever the caller gives (networks, optimizers, loss weights, replay
    buffer, counters); RNG states are added. The file is written to a temporary name and
    renamed, so a kill mid-write leaves the previous checkpoint intact.
    """

    def __init__(self, run_dir):
        self.path = Path(run_dir) / CHECKPOINT_NAME

    def exists(self) -> bool:
        return self.path.exists()

    def save(self, payload: dict) -> Path:
        payload = {**payload, "rng": rng_state()}
        tmp = self.path.with_suffix(".pt.tmp")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(self.path)
        return self.path

    def load(self) -> dict:
        if not self.exists():
            raise FileNotFoundError(
                f"resume=true but there is no checkpoint at {self.path}; run once without resume first."
            )
        payload = torch.load(self.path, map_location="cpu", weights_only=False)
        set_rng_state(payload["rng"])
        return payload


def checkpoint_frames(run_dir) -> int | None:
    """The frame count of ``run_dir``'s checkpoint, or None if it has none."""
    path = Path(run_dir) / CHECKPOINT_NAME
    if not path.exists():
        return None
    return int(torch.load(path, map_location="cpu", weights_only=False)["frames"])

"""Checkpoints that let an interrupted run continue exactly where it stopped.

``run_dir/checkpoint.pt`` is one torch file written atomically (temporary file, fsync, rename,
directory fsync): a kill at any moment leaves either the previous checkpoint or the complete new
one, so its header and its payload always agree. It holds tensors and plain Python values only
(RNG states included), and it is read with ``torch.load(..., weights_only=True)``: a crafted
file cannot run code, and a file that is not a checkpoint is refused with its path.

The header (``payload["header"]``: format, frames, ...) is read by :func:`checkpoint_frames`
with a memory-mapped load, which unpickles the small structure and touches none of the tensor
data (the replay rows, the networks).
"""

from __future__ import annotations

import os
import random
import signal
from pathlib import Path

import numpy as np
import torch

from torchrl_safe.io import FileFormatError, atomic_torch_save, require_mapping, safe_torch_load

CHECKPOINT_NAME = "checkpoint.pt"
CHECKPOINT_FORMAT = "torchrl_safe.checkpoint/2"
EXPECTED = "a torchrl-safe checkpoint (the checkpoint.pt a training run of this version writes)"
# Tests only: SIGKILL this process once a trainer has finished the batch/epoch reaching these frames.
KILL_ENV = "TORCHRL_SAFE_TEST_SIGKILL_AT_FRAMES"


class CheckpointError(FileFormatError):
    """A checkpoint file that cannot be used."""


def rng_state() -> dict:
    """The global RNG states of torch, numpy and ``random``, as tensors and plain values."""
    name, key, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"name": str(name), "key": torch.from_numpy(np.asarray(key, dtype=np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": random.getstate(),
    }


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    version, internal, gauss = state["python"]
    random.setstate((int(version), tuple(int(x) for x in internal), gauss))


def _check_rng(state, path) -> None:
    try:
        require_mapping(state, path, EXPECTED + " (its RNG state)", ("torch", "numpy", "python"))
        if not isinstance(state["torch"], torch.Tensor) or state["torch"].dtype != torch.uint8:
            raise TypeError("torch state")
        require_mapping(state["numpy"], path, EXPECTED, ("name", "key", "pos", "has_gauss", "cached_gaussian"))
        version, internal, _ = state["python"]
        if not isinstance(internal, tuple):
            raise TypeError("python state")
    except (TypeError, ValueError) as err:
        if isinstance(err, FileFormatError):
            raise CheckpointError(str(err)) from None
        raise CheckpointError(f"{path} is not {EXPECTED}: its RNG state is malformed ({err}).") from None


def read_checkpoint(path, mmap: bool = False) -> dict:
    """Load and check ``path`` (weights only); a :class:`CheckpointError` names what is wrong."""
    try:
        payload = safe_torch_load(path, EXPECTED, mmap=mmap)
        require_mapping(payload, path, EXPECTED, ("format", "header", "frames", "rng"))
    except FileFormatError as err:
        raise CheckpointError(str(err)) from None
    if payload["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not {EXPECTED} of this version: its format is {payload['format']!r}, "
                              f"expected {CHECKPOINT_FORMAT!r}.")
    header = payload["header"]
    if not isinstance(header, dict) or not isinstance(header.get("frames"), int) or header["frames"] != payload["frames"]:
        raise CheckpointError(f"{path} is not {EXPECTED}: its header does not match its payload.")
    return payload


class Checkpointer:
    """Atomically write and read ``run_dir/checkpoint.pt``.

    The payload is whatever the caller gives (networks, optimizers, loss weights, replay
    buffer, env and collector state, counters: tensors and plain values); a header and the RNG
    states are added. The file is written to a temporary name, fsynced and renamed, so a kill
    mid-write leaves the previous checkpoint intact.
    """

    def __init__(self, run_dir):
        self.path = Path(run_dir) / CHECKPOINT_NAME

    def exists(self) -> bool:
        return self.path.exists()

    def save(self, payload: dict) -> Path:
        header = {"format": CHECKPOINT_FORMAT, "frames": int(payload["frames"])}
        for k in ("updates", "epoch", "resumes"):
            if k in payload:
                header[k] = int(payload[k])
        payload = {"format": CHECKPOINT_FORMAT, "header": header, **payload, "rng": rng_state()}
        for stale in self.path.parent.glob(f".{self.path.name}.*.tmp"):  # left by a kill mid-write
            stale.unlink(missing_ok=True)
        return atomic_torch_save(payload, self.path)

    def load(self, restore_rng: bool = True) -> dict:
        if not self.exists():
            raise FileNotFoundError(
                f"resume=true but there is no checkpoint at {self.path}; run once without resume first."
            )
        payload = read_checkpoint(self.path)
        _check_rng(payload["rng"], self.path)
        if restore_rng:
            set_rng_state(payload["rng"])
        return payload


def checkpoint_frames(run_dir) -> int | None:
    """The frame count of ``run_dir``'s checkpoint (from its header), or None if it has none."""
    path = Path(run_dir) / CHECKPOINT_NAME
    if not path.exists():
        return None
    return int(read_checkpoint(path, mmap=True)["header"]["frames"])


def resume_frames(run_dir) -> int:
    """The frame count a ``resume=true`` launch continues from; exits with one line if there is no usable checkpoint."""
    try:
        frames = checkpoint_frames(run_dir)
    except FileFormatError as err:
        raise SystemExit(f"Refused: {err}") from None
    if frames is None:
        raise SystemExit(f"resume=true but there is no checkpoint in {run_dir}; run once without resume first.")
    return frames


def maybe_kill_for_test(frames: int) -> None:
    """SIGKILL this process if the test hook ``TORCHRL_SAFE_TEST_SIGKILL_AT_FRAMES`` <= ``frames``."""
    at = os.environ.get(KILL_ENV)
    if at and frames >= int(at):
        os.kill(os.getpid(), signal.SIGKILL)

"""Process-wide CPU settings of a training run: torch threads and the C allocator.

Small-network RL updates allocate and free the same few-hundred-kilobyte tensors thousands of
times per second. glibc's default ``malloc`` hands blocks above its (adaptive) mmap threshold
back to the kernel and trims the heap top eagerly, so the next update page-faults on fresh
memory: about 300 faults per WCSAC-IQN step on the Spy game, a fifth of its time. Keeping
such blocks on the heap (the same switches as ``MALLOC_MMAP_THRESHOLD_`` /
``MALLOC_TRIM_THRESHOLD_`` / ``MALLOC_TOP_PAD_``) removes the faults; the cost is a process
that keeps up to a few hundred megabytes it has freed. Only glibc on Linux is touched, and an
allocator already set through those environment variables is left alone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

import torch

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_ENV_KEYS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_")


def keep_freed_memory(mmap_threshold: int = 64 << 20, trim_threshold: int = 256 << 20, top_pad: int = 64 << 20) -> bool:
    """Ask glibc to serve blocks below ``mmap_threshold`` from the heap and to trim it lazily.

    Returns whether the settings were applied (``False`` off glibc or when the environment
    already sets them).
    """
    if not sys.platform.startswith("linux") or any(k in os.environ for k in _ENV_KEYS):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    ok = mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold)) == 1
    ok = mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)) == 1 and ok
    return mallopt(_M_TOP_PAD, int(top_pad)) == 1 and ok


def configure_cpu(threads: int) -> None:
    """The recipes' runtime set-up: ``threads`` torch intra-op threads and :func:`keep_freed_memory`."""
    if int(threads) < 1:
        raise ValueError(f"threads={threads} is not allowed: it must be a positive integer.")
    torch.set_num_threads(int(threads))
    keep_freed_memory()

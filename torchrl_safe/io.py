"""Files a run writes and reads: atomic writes and refusal of files that are not what they should be.

* :func:`atomic_write_text`, :func:`atomic_write_bytes`, :func:`atomic_torch_save` write to a
  temporary file in the same directory, flush and ``fsync`` it, rename it over the target and
  ``fsync`` the directory: after a kill (SIGKILL, power loss) the target is either the old file
  or the complete new one, never a mix.
* :func:`safe_torch_load` loads with ``torch.load(..., weights_only=True)`` (tensors and plain
  Python values only: a crafted pickle cannot run code) and turns every failure (not a zip, a
  truncated file, a forbidden global) into a :class:`FileFormatError` naming the file and what
  was expected; :func:`read_json` does the same for JSON files.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import tempfile
from pathlib import Path

import torch


class FileFormatError(ValueError):
    """A file is not what it should be (corrupt, truncated, crafted, or another kind of file)."""


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # e.g. platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_write(path, write) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)
    return path


def atomic_write_bytes(path, data: bytes) -> Path:
    return _atomic_write(path, lambda f: f.write(data))


def atomic_write_text(path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_torch_save(obj, path) -> Path:
    return _atomic_write(path, lambda f: torch.save(obj, f))


def safe_torch_load(path, expected: str, mmap: bool = False):
    """``torch.load(path, weights_only=True)``, or a :class:`FileFormatError` naming ``path`` and ``expected``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"No file at {path} (expected {expected}).")
    try:
        return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as err:  # a forbidden global: a crafted or foreign pickle
        lines = [ln.strip() for ln in str(err).splitlines() if "Unsupported" in ln]
        what = re.sub(r"\x1b\[[0-9;]*m", "", lines[0]).split(" Please use")[0][:200] if lines else \
            "objects other than tensors and plain values"
        raise FileFormatError(
            f"{path} is refused: it is not {expected}; it holds objects that are never unpickled ({what})."
        ) from None
    except Exception as err:  # noqa: BLE001  (a damaged file makes torch fail in many ways: all mean the same)
        raise FileFormatError(
            f"{path} is not {expected}: it cannot be read as a torch file "
            f"({type(err).__name__}: {str(err).strip().splitlines()[0][:200] if str(err).strip() else ''}); "
            "is it truncated or corrupt?"
        ) from None


def read_json(path, expected: str):
    """The parsed JSON of ``path``, or a :class:`FileFormatError` naming it and ``expected``."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise FileFormatError(f"{path} is not {expected}: it is not valid JSON ({err}).") from None


def require_mapping(payload, path, expected: str, keys=()) -> dict:
    """Check that a loaded payload is a dict with ``keys``; else a :class:`FileFormatError`."""
    if not isinstance(payload, dict):
        raise FileFormatError(f"{path} is not {expected}: it holds a {type(payload).__name__}, not a dict.")
    missing = [k for k in keys if k not in payload]
    if missing:
        raise FileFormatError(f"{path} is not {expected}: it lacks {', '.join(map(repr, missing))}.")
    return payload


__all__ = [
    "FileFormatError",
    "atomic_torch_save",
    "atomic_write_bytes",
    "atomic_write_text",
    "read_json",
    "require_mapping",
    "safe_torch_load",
]

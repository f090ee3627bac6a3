"""Run logging: a torchrl logger (CSV, TensorBoard or wandb) plus ``progress.csv``.

``progress.csv`` holds one row per log point with every metric, written and flushed as
training goes. On resume, rows written after the checkpoint being resumed are dropped
(from it and from the CSV logger's files) so the continued run neither loses nor repeats
rows. Every rewrite (truncation, a new column) is atomic: the file is written whole to a
temporary name, fsynced and renamed, so a kill leaves the old or the new file, never a cut one.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

from torchrl.record.loggers import get_logger

from torchrl_safe.io import atomic_write_text

PROGRESS_NAME = "progress.csv"


def _truncate_csv(path: Path, max_step: int, step_column: int | str) -> None:
    if not path.exists():
        return
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    header, body = (rows[0], rows[1:]) if isinstance(step_column, str) else (None, rows)
    col = header.index(step_column) if header else step_column
    kept = [r for r in body if r and float(r[col]) <= max_step]
    buf = io.StringIO(newline="")
    writer = csv.writer(buf)
    if header:
        writer.writerow(header)
    writer.writerows(kept)
    atomic_write_text(path, buf.getvalue())


class RunLogger:
    """Log scalar rows keyed by ``frames`` to ``run_dir``.

    Args:
        run_dir: where ``progress.csv`` and the backend's files go.
        backend: ``csv``, ``tensorboard``, ``wandb`` or ``none``.
        experiment: the experiment name given to the torchrl logger.
        resume_frames: when resuming, the checkpoint's frame count: later rows are dropped.
    """

    def __init__(self, run_dir, backend: str = "csv", experiment: str = "run", project: str = "torchrl-safe",
                 resume_frames: int | None = None):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.run_dir / PROGRESS_NAME
        self.backend = backend
        if resume_frames is None:
            if self.path.exists():
                self.path.unlink()
            scalars = self.run_dir / "logs" / experiment / "scalars"
            for f in scalars.rglob("*.csv") if scalars.exists() else []:
                f.unlink()
        else:
            _truncate_csv(self.path, resume_frames, "frames")
            scalars = self.run_dir / "logs" / experiment / "scalars"
            for f in scalars.rglob("*.csv") if scalars.exists() else []:
                _truncate_csv(f, resume_frames, 0)
        self.columns: list[str] | None = None
        if self.path.exists():
            with open(self.path, newline="") as f:
                header = next(csv.reader(f), None)
            self.columns = header
        self.logger = None
        if backend != "none":
            kwargs = {}
            if backend == "wandb":
                kwargs["wandb_kwargs"] = {"project": project, "dir": str(self.run_dir)}
            self.logger = get_logger(backend, logger_name=str(self.run_dir / "logs"), experiment_name=experiment, **kwargs)

    def log(self, frames: int, metrics: dict) -> None:
        row = {"frames": frames, **{k: float(v) for k, v in metrics.items()}}
        if self.columns is None or any(k not in self.columns for k in row):
            old = self.rows()
            self.columns = list(self.columns or []) + [k for k in row if k not in (self.columns or [])]
            buf = io.StringIO(newline="")
            writer = csv.DictWriter(buf, fieldnames=self.columns, restval="nan")
            writer.writeheader()
            writer.writerows(old)
            atomic_write_text(self.path, buf.getvalue())
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([row.get(c, math.nan) for c in self.columns])
        if self.logger is not None:
            for k, v in row.items():
                if k != "frames":
                    self.logger.log_scalar(k, v, step=frames)

    def rows(self) -> list[dict]:
        if not self.path.exists():
            return []
        with open(self.path, newline="") as f:
            return list(csv.DictReader(f))

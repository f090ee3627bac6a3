r"""Two replay buffers, guide samples and student samples, with an exact-count batch split.

Control-switch sampling (Algorithm 6, lines 8-12) stores the guide's transitions in
:math:`\mathcal D^\diamond` and the student's in :math:`\mathcal D^\circ`, and draws each batch with
:math:`P_{\mathcal D^\circ} = 0.75` from the student's buffer (section 5.4.1). Here a batch of
``B`` holds exactly ``⌊P·B + 1/2⌋`` student samples and ``B - round(P·B)`` guide samples
(192 + 64 of 256, 24 + 8 of 32), rather than torchrl's ``ReplayBufferEnsemble``, whose split is
only right on average.

While one buffer holds less than a batch (early in training: the student has not paid a cost
yet, so the guide has not acted), the two buffers are sampled as one: a batch's rows are
split in proportion to the buffers' sizes, so updates start as soon as the buffers hold a batch
together and never stall on an empty buffer. The published code instead waits until both hold
a batch (``require_both=True``); with a student that pays no cost it never updates.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.data import TensorDictReplayBuffer

from torchrl_safe.replay_storage import CompactTensorStorage  # checkpoints hold the filled rows only

from torchrl_safe.collectors.switch_policy import GUIDE_ACTED_KEY


class MixtureReplay:
    """Guide and student buffers, split by the ``guide_acted`` entry the switch policy writes.

    Args:
        capacity: the size of **each** buffer (the published code gives each half the replay size).
        student_fraction: :math:`P_{\\mathcal D^\\circ}`, the share of every batch drawn from the
            student's buffer (0.75).
        split_key: the bool entry telling which policy acted (``"guide_acted"``).
        require_both: ``False`` (default): updates may start once the buffers hold a batch
            together; until both hold a batch, rows are drawn from the two in proportion to
            their sizes (one buffer as it were), then with the exact ``student_fraction`` split.
            ``True`` (published): :meth:`ready` waits until both buffers hold a batch (a
            student that never pays a cost is then never trained).
        batch_size: the default batch size of :meth:`sample` and :meth:`ready` (so the buffer can
            stand in for a torchrl replay buffer in a training loop).
        device: the storage device.
    """

    def __init__(
        self,
        capacity: int,
        student_fraction: float = 0.75,
        split_key=GUIDE_ACTED_KEY,
        require_both: bool = False,
        batch_size: int | None = None,
        device="cpu",
    ):
        if int(capacity) < 1:
            raise ValueError(f"capacity={capacity} is not allowed: it must be >= 1.")
        if not 0.0 <= student_fraction <= 1.0:
            raise ValueError(f"student_fraction={student_fraction} is not allowed: it lies in [0, 1].")
        if batch_size is not None and int(batch_size) < 1:
            raise ValueError(f"batch_size={batch_size} is not allowed: it must be >= 1.")
        self.batch_size = None if batch_size is None else int(batch_size)
        self.require_both = bool(require_both)
        self.capacity = int(capacity)
        self.student_fraction = float(student_fraction)
        self.split_key = split_key
        self.student = TensorDictReplayBuffer(storage=CompactTensorStorage(self.capacity, device=device))
        self.guide = TensorDictReplayBuffer(storage=CompactTensorStorage(self.capacity, device=device))

    def split_counts(self, batch_size: int) -> tuple[int, int]:
        """``(student, guide)`` sample counts of a batch of ``batch_size``."""
        n_student = int(math.floor(self.student_fraction * batch_size + 0.5))
        return n_student, batch_size - n_student

    def extend(self, data: TensorDictBase) -> tuple[int, int]:
        """Store a collected batch (any batch shape); returns how many went to (student, guide)."""
        flat = data.reshape(-1)
        acted = flat.get(self.split_key, None)
        if acted is None:
            raise KeyError(
                f"MixtureReplay: the batch has no {self.split_key!r} entry; collect it with a GuideStudentPolicy."
            )
        acted = acted.reshape(flat.shape[0], -1).any(-1)
        n_guide = int(acted.sum())
        if n_guide:
            self.guide.extend(flat[acted])
        if n_guide < flat.shape[0]:
            self.student.extend(flat[~acted])
        return flat.shape[0] - n_guide, n_guide

    def __len__(self) -> int:
        return len(self.student) + len(self.guide)

    def _batch(self, batch_size: int | None) -> int:
        batch_size = self.batch_size if batch_size is None else batch_size
        if batch_size is None:
            raise ValueError("MixtureReplay: give batch_size here or when building the buffer.")
        return int(batch_size)

    def ready(self, batch_size: int | None = None) -> bool:
        """True once the buffers hold ``batch_size`` samples together (``require_both``: each of them)."""
        batch_size = self._batch(batch_size)
        if not self.require_both:
            return len(self) >= batch_size
        return len(self.student) >= batch_size and len(self.guide) >= batch_size

    def sample_counts(self, batch_size: int | None = None) -> tuple[int, int]:
        """``(student, guide)`` counts of the next batch: the exact split once both buffers hold a
        batch (always with ``require_both``), else in proportion to the buffers' sizes."""
        batch_size = self._batch(batch_size)
        n_s, n_g = len(self.student), len(self.guide)
        if self.require_both or (n_s >= batch_size and n_g >= batch_size) or n_s + n_g == 0:
            return self.split_counts(batch_size)
        n_guide = int(math.floor(batch_size * n_g / (n_s + n_g) + 0.5))
        return batch_size - n_guide, n_guide

    def sample(self, batch_size: int | None = None) -> TensorDictBase:
        """A batch of :meth:`sample_counts` student and guide samples (student rows first)."""
        batch_size = self._batch(batch_size)
        n_student, n_guide = self.sample_counts(batch_size)
        for name, n, buf in (("student", n_student, self.student), ("guide", n_guide, self.guide)):
            if n and len(buf) == 0:
                raise RuntimeError(f"MixtureReplay: the {name} buffer is empty; check ready(batch_size) first.")
        parts = []
        if n_student:
            parts.append(self.student.sample(n_student))
        if n_guide:
            parts.append(self.guide.sample(n_guide))
        return torch.cat(parts, 0) if len(parts) > 1 else parts[0]

    def sample_columns(self, keys, batch_size: int | None = None) -> tuple[torch.Tensor, ...]:
        """The entries ``keys`` of the batch :meth:`sample` draws (the same index draws, the same rows in the same
        order), as plain tensors read from the storages: a vectorized group's fast path (hand-written: torchrl's
        ``sample`` bookkeeping and the TensorDicts it builds cost more than a 32x32 update)."""
        batch_size = self._batch(batch_size)
        n_student, n_guide = self.sample_counts(batch_size)
        drawn = []
        for name, n, buf in (("student", n_student, self.student), ("guide", n_guide, self.guide)):
            if n and len(buf) == 0:
                raise RuntimeError(f"MixtureReplay: the {name} buffer is empty; check ready(batch_size) first.")
            if n:
                drawn.append((buf._storage._storage, buf._storage._rand_given_ndim(n)))
        out = []
        for key in keys:
            parts = [rows.get(key)[index] for rows, index in drawn]
            out.append(torch.cat(parts, 0) if len(parts) > 1 else parts[0])
        return tuple(out)

    def set_rng(self, generator: torch.Generator) -> None:
        """Draw both buffers' sample indices from ``generator`` (torchrl's ``ReplayBuffer.set_rng``; a run of a
        vectorized group samples from its own stream)."""
        self.student.set_rng(generator)
        self.guide.set_rng(generator)

    def state_dict(self) -> dict:
        return {"student": self.student.state_dict(), "guide": self.guide.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.student.load_state_dict(state["student"])
        self.guide.load_state_dict(state["guide"])

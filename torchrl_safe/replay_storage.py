"""A replay storage whose checkpoint holds the rows written, not the capacity.

torchrl's ``LazyTensorStorage`` pre-allocates ``max_size`` rows at the first write and its
``state_dict`` returns the whole allocation (1.06 GB for 10^6 PointGoal frames, whatever was
collected). :class:`CompactTensorStorage` is the same storage, except that its ``state_dict``
holds a copy of the filled rows ``[:len]`` only (a copy: a saved view would drag the whole
allocation into the file) and its ``load_state_dict`` allocates the full capacity again and
copies them back, so sampling, writing and wrap-around continue exactly as before the save.
"""

from __future__ import annotations

from tensordict import TensorDict, is_tensor_collection
from torchrl.data import LazyTensorStorage

COMPACT_FORMAT = "torchrl_safe.compact_storage/1"


class CompactTensorStorage(LazyTensorStorage):
    """``LazyTensorStorage`` with a checkpoint of the filled rows only."""

    def state_dict(self) -> dict:
        n = len(self)
        storage = self._storage
        if storage is None or n == 0:
            rows = {}
        elif is_tensor_collection(storage):
            rows = storage[:n].clone().state_dict()
        else:  # a plain tensor storage
            rows = storage[:n].clone()
        return {"format": COMPACT_FORMAT, "_storage": rows, "rows": n, "max_size": int(self.max_size),
                "initialized": self.initialized, "_len": self._len}

    def load_state_dict(self, state_dict) -> None:
        if state_dict.get("format") != COMPACT_FORMAT:  # a full LazyTensorStorage state
            return super().load_state_dict(state_dict)
        if int(state_dict["max_size"]) != int(self.max_size):
            raise ValueError(f"the saved replay has capacity {state_dict['max_size']}, this one {self.max_size} "
                             "(schedule.buffer_size changed?).")
        n = int(state_dict["rows"])
        saved = state_dict["_storage"]
        if n:
            rows = TensorDict().load_state_dict(saved, strict=False) if isinstance(saved, dict) else saved
            if rows.shape[0] != n:
                raise ValueError(f"the saved replay holds {rows.shape[0]} rows, its header says {n}.")
            if self._storage is None:
                self._init(rows[0])
            self._storage[:n] = rows
        self.initialized = state_dict["initialized"]
        self._len = state_dict["_len"]
        self._bump_mutation_revision()

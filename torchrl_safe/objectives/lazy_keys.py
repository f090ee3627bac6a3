"""``in_keys`` computed on first use, as torchrl's ``SACLoss`` does, shared by the library's losses."""

from __future__ import annotations


class LazyInKeys:
    """Mixin for a ``LossModule``: ``in_keys`` is built by ``_set_in_keys()`` on first read.

    A loss resets ``self._in_keys = None`` whenever ``set_keys`` renames an entry (in
    ``_forward_value_estimator_keys``), so the next read rebuilds the list from the current keys.
    Assigning ``in_keys`` overrides the computed list.
    """

    _in_keys = None

    def _set_in_keys(self) -> None:
        raise NotImplementedError

    @property
    def in_keys(self):
        """The entries :meth:`forward` reads, under the loss's current keys."""
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

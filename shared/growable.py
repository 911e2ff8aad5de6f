"""A numpy array that grows by doubling: appending k items costs O(k) amortised.

The similarity index keeps its packed rows and trees in these, the library its per-row and
per-sequence metadata, a goal view its distances to the goal.
"""

from __future__ import annotations

import numpy as np


class Growable:
    """A 1-D (or row-shaped) numpy buffer with ``append``/``extend`` and a live ``view``."""

    def __init__(self, dtype, row_shape: tuple[int, ...] = (), capacity: int = 16):
        self._buf = np.zeros((capacity, *row_shape), dtype=dtype)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    @property
    def view(self) -> np.ndarray:
        """The filled part (a view: valid until the next append)."""
        return self._buf[: self._n]

    @property
    def nbytes(self) -> int:
        """Bytes held, spare capacity included."""
        return self._buf.nbytes

    def _reserve(self, n: int) -> None:
        if n > len(self._buf):
            cap = max(n, 2 * len(self._buf))
            buf = np.zeros((cap, *self._buf.shape[1:]), dtype=self._buf.dtype)
            buf[: self._n] = self._buf[: self._n]
            self._buf = buf

    def append(self, value) -> int:
        """Add one item; its position."""
        self._reserve(self._n + 1)
        self._buf[self._n] = value
        self._n += 1
        return self._n - 1

    def extend(self, values) -> None:
        values = np.asarray(values, dtype=self._buf.dtype)
        k = len(values)
        self._reserve(self._n + k)
        self._buf[self._n : self._n + k] = values
        self._n += k

    def extend_fill(self, k: int, value) -> None:
        """k more items, each ``value`` (``extend(np.full(k, value))`` without the array)."""
        self._reserve(self._n + k)
        self._buf[self._n : self._n + k] = value
        self._n += k

    def grow_zeroed(self, k: int) -> np.ndarray:
        """k more zeroed items, returned as a writable view."""
        self._reserve(self._n + k)
        self._buf[self._n : self._n + k] = 0
        self._n += k
        return self._buf[self._n - k : self._n]

    def truncate(self, n: int) -> None:
        """Keep the first n items only."""
        self._n = min(self._n, n)

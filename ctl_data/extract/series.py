"""Time series collected message by message during the pass over a bag, in numpy chunks.

A Python list of tuples costs about 230 bytes per odometry row (a tuple and six float objects);
an hour of 50 Hz odometry is 180,000 rows, 40 MB that way and 8.6 MB here (48 bytes a row). The
values are stored as they come (a Python float is a float64, a stamp an int64), so
:meth:`Series.array` is bit for bit what ``np.asarray(list_of_rows, dtype)`` gave.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: Rows per chunk: an hour of 50 Hz odometry is 22 chunks.
CHUNK_ROWS = 8192


class Series:
    """Rows of ``width`` values (``width=0``: scalars) appended one at a time."""

    def __init__(self, width: int, dtype: type[np.generic] | np.dtype[np.generic],
                 chunk: int = CHUNK_ROWS) -> None:
        self.width, self.dtype, self.chunk = width, np.dtype(dtype), chunk
        self._full: list[np.ndarray] = []
        self._done = 0  # rows in self._full
        self._cur = self._new()
        self._n = 0  # rows in the current chunk

    def _new(self) -> np.ndarray:
        shape = (self.chunk, self.width) if self.width else (self.chunk,)
        return np.empty(shape, dtype=self.dtype)

    def append(self, row: float | int | Sequence[float]) -> None:
        if self._n == self.chunk:
            self._full.append(self._cur)
            self._done += self._n
            self._cur = self._new()
            self._n = 0
        self._cur[self._n] = row
        self._n += 1

    def __len__(self) -> int:
        return self._done + self._n

    def array(self) -> np.ndarray:
        """Every row so far, one array: (n,) or (n, width). The chunks are let go: the series
        holds this array from then on (rows appended later follow it), so the rows are not in
        memory twice while the traction stage uses them. The caller does not write into it."""
        out: np.ndarray = np.concatenate([*self._full, self._cur[:self._n]])
        self._full, self._done = [out], len(out)
        self._cur, self._n = self._new(), 0
        return out

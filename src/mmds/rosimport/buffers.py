"""Compact growing columns for pass 1 of ``mmds import``: values appended one message at a time
(stamps, low-dimensional rows) or one packet at a time (events) without a Python object per value.

A Python list of ints costs ~36 bytes per stamp and a list of small arrays ~100 bytes of overhead
per message; a :class:`Column` costs the values' own bytes plus one partly filled chunk, and
:meth:`Column.finish` joins the pieces into one array while freeing them, so the peak is the data
plus one piece (a plain ``np.concatenate`` of a list holds everything twice).
"""

from __future__ import annotations

import numpy as np

CHUNK_ROWS = 65_536  # rows staged per chunk for one-row appends


class Column:
    """A growing array of ``dtype`` rows (``width`` None: scalars; else ``(width,)`` rows)."""

    def __init__(self, dtype, width: int | None = None, chunk: int = CHUNK_ROWS):
        self.dtype, self.width, self.chunk = np.dtype(dtype), width, chunk
        self._pieces: list[np.ndarray] = []
        self._stage: np.ndarray | None = None
        self._fill = 0
        self._len = 0

    def __len__(self) -> int:
        return self._len

    def _shape(self, n: int) -> tuple[int, ...]:
        return (n,) if self.width is None else (n, self.width)

    def append(self, row) -> None:
        """Add one row (a scalar, or ``width`` values)."""
        if self._stage is None:
            self._stage = np.empty(self._shape(self.chunk), self.dtype)
        self._stage[self._fill] = row
        self._fill += 1
        self._len += 1
        if self._fill == self.chunk:
            self._flush()

    def extend(self, rows: np.ndarray) -> None:
        """Add many rows at once (kept as one piece, not copied)."""
        if len(rows) == 0:
            return
        self._flush()
        self._pieces.append(np.asarray(rows, self.dtype))
        self._len += len(rows)

    def _flush(self) -> None:
        if self._fill:
            self._pieces.append(self._stage[: self._fill].copy())
        self._stage, self._fill = None, 0

    def finish(self) -> np.ndarray:
        """All rows as one array; the column is empty afterwards."""
        self._flush()
        out = np.empty(self._shape(self._len), self.dtype)
        at = 0
        self._pieces.reverse()
        while self._pieces:  # free each piece once copied: peak = the data + one piece
            piece = self._pieces.pop()
            out[at: at + len(piece)] = piece
            at += len(piece)
        self._len = 0
        return out

"""Compressed sparse rows: one compact result per subscriber without Python lists."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Csr:
    """Row ``i`` owns ``indices[offsets[i]:offsets[i + 1]]`` (and the same slice of ``values``)."""

    offsets: np.ndarray  # (n_rows + 1,) int64
    indices: np.ndarray  # (nnz,) int64
    values: np.ndarray | None = None  # (nnz, ...) per-entry payload, e.g. awareness levels

    @property
    def n_rows(self) -> int:
        return len(self.offsets) - 1

    def row(self, i: int) -> np.ndarray:
        return self.indices[self.offsets[i] : self.offsets[i + 1]]

    def row_ids(self) -> np.ndarray:
        """The row of every entry (the inverse of ``offsets``)."""
        return np.repeat(np.arange(self.n_rows), np.diff(self.offsets))


def csr_from_sorted_rows(
    rows: np.ndarray, indices: np.ndarray, n_rows: int, values: np.ndarray | None = None
) -> Csr:
    """Build a CSR from entries already grouped by ascending row."""
    counts = np.bincount(rows, minlength=n_rows) if len(rows) else np.zeros(n_rows, np.int64)
    offsets = np.zeros(n_rows + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    return Csr(offsets, np.asarray(indices, np.int64), values)


def expand_ranges(starts: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate ``arange(s, s + c)`` for every range; also return which range each came from.

    This is the gather step of grid hashing: ranges of a sorted entity array become one flat
    candidate list in O(output) numpy work.
    """
    counts = np.asarray(counts, np.int64)
    total = int(counts.sum())
    owner = np.repeat(np.arange(len(counts)), counts)
    if total == 0:
        return np.zeros(0, np.int64), owner
    ends = np.cumsum(counts)
    # position within its range = global position - start of its range in the flat output
    within = np.arange(total) - np.repeat(ends - counts, counts)
    return np.repeat(np.asarray(starts, np.int64), counts) + within, owner

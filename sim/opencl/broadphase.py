"""Device broad phase: uniform-grid hashing by sorted cell keys (``broadphase.self_pairs``
and ``StaticGrid.query``).

Cell entries are generated per body, sorted on the device by a bitonic sort on
(key, body) and paired per run of equal keys; movers are looked up in the static grid by
binary search. Counts are turned into output offsets by a device prefix sum, so nothing
but the final pairs (and a few sizes) comes back to the host. The pairs and their order
equal the numpy reference exactly: the kernels repeat its integer arithmetic and its
``floor(x / cell)`` (correctly rounded in OpenCL double precision), and the sort order on
(key, body) is that of numpy's stable sort. Counts are int32 (under 2**31 entries).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import numpy as np

from dve.sim.physics.broadphase import StaticGrid

if TYPE_CHECKING:
    from dve.sim.opencl.backend import OpenCLBackend

_EMPTY = (np.zeros(0, np.int64), np.zeros(0, np.int64))


def exclusive_scan(dev: OpenCLBackend, data: Any, n: int) -> int:
    """In-place exclusive prefix sum of ``n`` int32 on the device; returns the total."""
    group = dev.group_size
    blocks = -(-n // group)
    sums = dev.scratch(blocks, np.int32)
    last = np.zeros(1, np.int32)
    dev.read(last, data, offset=n - 1)
    dev.launch("scan_block", blocks * group, data, sums, np.int32(n),
               dev.cl.LocalMemory(4 * group))
    if blocks > 1:
        exclusive_scan(dev, sums, blocks)
        dev.launch("scan_add", blocks * group, data, sums, np.int32(n))
    prefix = np.zeros(1, np.int32)
    dev.read(prefix, data, offset=n - 1)
    return int(prefix[0] + last[0])


def _bitonic_sort(dev: OpenCLBackend, key: Any, body: Any, size: int) -> None:
    k = 2
    while k <= size:
        j = k // 2
        while j > 0:
            dev.launch("bitonic_stage", size, key, body, np.int32(j), np.int32(k),
                       np.int32(size))
            j //= 2
        k *= 2


@dataclasses.dataclass
class _Entries:
    lo: Any
    hi: Any
    key: Any
    body: Any
    count: int
    padded: int


def _entries(dev: OpenCLBackend, lo: np.ndarray, hi: np.ndarray, cell: float,
             pad: bool) -> _Entries:
    """(key, body) for every cell each box overlaps, in body order; ``pad`` fills up to a
    power of two with entries that sort last."""
    n, i32 = lo.shape[0], np.int32
    glo, ghi = dev.buffer(lo), dev.buffer(hi)
    cmin, span = dev.scratch(3 * n, np.int64), dev.scratch(3 * n, i32)
    count, start = dev.scratch(n, i32), dev.scratch(n, i32)
    dev.launch("cell_counts", n, glo, ghi, np.float64(cell), cmin, span, count, i32(n))
    dev.copy(start, count, n * 4)
    entries = exclusive_scan(dev, start, n)
    padded = 1 << max(entries - 1, 0).bit_length() if pad else entries
    key, body = dev.scratch(padded, np.int64), dev.scratch(padded, i32)
    dev.launch("cell_entries", n, cmin, span, start, count, key, body, i32(n), i32(entries),
               i32(padded))
    return _Entries(glo, ghi, key, body, entries, padded)


def _emit(dev: OpenCLBackend, kernel: str, entries: int, *args: Any
          ) -> tuple[np.ndarray, np.ndarray]:
    """Run a count pass and a write pass of a pair kernel (``... count, offset, out_i,
    out_j, entries, write``) and return the pairs."""
    i32 = np.int32
    count, offset = dev.scratch(entries, i32), dev.scratch(entries, i32)
    dev.launch(kernel, entries, *args, count, offset, offset, offset, i32(entries), i32(0))
    dev.copy(offset, count, entries * 4)
    total = exclusive_scan(dev, offset, entries)
    if total == 0:
        return _EMPTY
    out_i, out_j = dev.scratch(total, i32), dev.scratch(total, i32)
    dev.launch(kernel, entries, *args, count, offset, out_i, out_j, i32(entries), i32(1))
    i, j = np.empty(total, i32), np.empty(total, i32)
    dev.read(i, out_i)
    dev.read(j, out_j)
    return i.astype(np.int64), j.astype(np.int64)


def self_pairs(dev: OpenCLBackend, lo: np.ndarray, hi: np.ndarray,
               cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Device twin of :func:`broadphase.self_pairs` (same pairs, same order)."""
    if lo.shape[0] == 0:
        return _EMPTY
    ent = _entries(dev, lo, hi, cell, pad=True)
    if ent.count < 2:
        return _EMPTY
    _bitonic_sort(dev, ent.key, ent.body, ent.padded)
    return _emit(dev, "run_pairs", ent.count, ent.key, ent.body, ent.lo, ent.hi,
                 np.float64(cell))


class StaticUpload:
    """The static grid's sorted entries and boxes on the device, kept while the grid is."""

    def __init__(self, dev: OpenCLBackend, grid: StaticGrid) -> None:
        self.grid = grid
        self.key, self.body = dev.buffer(grid.keys, np.int64), dev.buffer(grid.entry_body,
                                                                          np.int32)
        self.lo, self.hi = dev.buffer(grid.lo), dev.buffer(grid.hi)
        # Statics too big for the grid are few; the reference handles them.
        self.large_only = dataclasses.replace(grid, keys=grid.keys[:0],
                                              entry_body=grid.entry_body[:0])


def static_pairs(dev: OpenCLBackend, upload: StaticUpload, lo: np.ndarray,
                 hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Device twin of :meth:`broadphase.StaticGrid.query` (same pairs, same order)."""
    grid = upload.grid
    i, j = _EMPTY
    if lo.shape[0] and grid.keys.shape[0]:
        ent = _entries(dev, lo, hi, grid.cell, pad=False)
        if ent.count:
            i, j = _emit(dev, "static_pairs", ent.count, ent.key, ent.body, upload.key,
                         upload.body, np.int32(grid.keys.shape[0]), ent.lo, ent.hi,
                         upload.lo, upload.hi, np.float64(grid.cell))
    if grid.large.shape[0] == 0:
        return i, j
    li, lj = upload.large_only.query(lo, hi)
    return np.concatenate((i, li)), np.concatenate((j, lj))

"""Device broad phase: uniform-grid hashing by sorted cell keys (``broadphase.self_pairs``).

Cell entries are generated per body, sorted on the device by a bitonic sort on
(key, body) and paired per run of equal keys; counts are turned into output offsets by a
device prefix sum, so nothing but the final pairs (and two sizes) comes back to the host.
The pairs and their order equal the numpy reference exactly: the kernels repeat its
integer arithmetic and its ``floor(x / cell)`` (correctly rounded in OpenCL double
precision), and the sort order on (key, body) is that of numpy's stable sort.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .opencl_backend import OpenCLBackend

_EMPTY = (np.zeros(0, np.int64), np.zeros(0, np.int64))


def exclusive_scan(dev: OpenCLBackend, data: object, n: int) -> int:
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


def _bitonic_sort(dev: OpenCLBackend, key: object, body: object, size: int) -> None:
    k = 2
    while k <= size:
        j = k // 2
        while j > 0:
            dev.launch("bitonic_stage", size, key, body, np.int32(j), np.int32(k), np.int32(size))
            j //= 2
        k *= 2


def self_pairs(dev: OpenCLBackend, lo: np.ndarray, hi: np.ndarray,
               cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Device twin of :func:`broadphase.self_pairs` (same pairs, same order)."""
    n = lo.shape[0]
    if n == 0:
        return _EMPTY
    f64, i32 = np.float64, np.int32
    glo, ghi = dev.buffer(lo, f64), dev.buffer(hi, f64)
    cmin, span = dev.scratch(3 * n, np.int64), dev.scratch(3 * n, i32)
    count, start = dev.scratch(n, i32), dev.scratch(n, i32)
    dev.launch("cell_counts", n, glo, ghi, f64(cell), cmin, span, count, i32(n))
    dev.copy(start, count, n * 4)
    entries = exclusive_scan(dev, start, n)
    if entries < 2:
        return _EMPTY
    padded = 1 << (entries - 1).bit_length()
    key, body = dev.scratch(padded, np.int64), dev.scratch(padded, i32)
    dev.launch("cell_entries", n, cmin, span, start, count, key, body, i32(n), i32(entries),
               i32(padded))
    _bitonic_sort(dev, key, body, padded)
    pair_count, offset = dev.scratch(entries, i32), dev.scratch(entries, i32)
    dev.launch("run_pairs", entries, key, body, glo, ghi, f64(cell), pair_count, offset,
               offset, offset, i32(entries), i32(0))
    dev.copy(offset, pair_count, entries * 4)
    total = exclusive_scan(dev, offset, entries)
    if total == 0:
        return _EMPTY
    out_i, out_j = dev.scratch(total, i32), dev.scratch(total, i32)
    dev.launch("run_pairs", entries, key, body, glo, ghi, f64(cell), pair_count, offset,
               out_i, out_j, i32(entries), i32(1))
    i, j = np.empty(total, i32), np.empty(total, i32)
    dev.read(i, out_i)
    dev.read(j, out_j)
    return i.astype(np.int64), j.astype(np.int64)

"""Broad phase: uniform-grid spatial hashing by sorting cell keys (seed ch. 6.2.11).

Every moving body is entered into each grid cell its (motion-inflated) box touches; the
entries are sorted by cell key and every run of equal keys yields its pairs, all with
array operations. A pair found in several shared cells is kept only in the cell holding
the low corner of the two boxes' intersection, so no de-duplication sort is needed.
Static bodies live in a second grid built only when static geometry changes and are
looked up by binary search; planes are tested against everyone; meshes through their
AABB trees (seed ch. 6.2.2: movers vs movers plus movers vs statics, never statics vs
statics).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dve.sim.physics.shapes import BOX, CAPSULE, SPHERE

_OFF = 1 << 20
_LARGE_STATIC_CELLS = 4096


def _keys(c: np.ndarray) -> np.ndarray:
    """Pack integer cell coordinates (k, 3) into one int64 key each."""
    c = c.astype(np.int64) + _OFF
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


def cell_entries(lo: np.ndarray, hi: np.ndarray, cell: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(body index, cell coords, key, first-cell bits) for every cell each box overlaps.

    Bit ``k`` of the last array is set where the entry's cell is the body's lowest cell
    along axis ``k``.
    """
    cmin = np.floor(lo / cell).astype(np.int64)
    span = np.floor(hi / cell).astype(np.int64) - cmin + 1
    count = span[:, 0] * span[:, 1] * span[:, 2]  # (not np.prod(axis=1): slow on 3 columns)
    body = np.repeat(np.arange(lo.shape[0]), count)
    start = np.cumsum(count) - count
    k = np.arange(body.shape[0]) - np.repeat(start, count)
    sx, sy = span[:, 0][body], span[:, 1][body]
    kx, rest = np.divmod(k, sx)[::-1]
    rest, ky = np.divmod(rest, sy)
    coords = cmin[body]
    coords[:, 0] += kx
    coords[:, 1] += ky
    coords[:, 2] += rest
    first = (kx == 0) | ((ky == 0) << 1) | ((rest == 0) << 2)
    return body, coords, _keys(coords), first.astype(np.uint8)


def _stable_order(coords: np.ndarray) -> np.ndarray:
    """``argsort(keys, kind="stable")`` of the entries' cells, four times faster.

    The cell coordinates are re-packed into just the bits their range needs, followed by
    the entry's index; the composite keys are unique, so one plain (SIMD) sort of them
    gives the stable order, read back from the low bits.
    """
    n = coords.shape[0]
    if n == 0:
        return np.zeros(0, np.int64)
    axes = [coords[:, k] - coords[:, k].min() for k in range(3)]  # (axis=0 reduces slowly)
    widths = [max(int(rel.max()).bit_length(), 1) for rel in axes]
    index_bits = max(int(n - 1).bit_length(), 1)
    if sum(widths) + index_bits > 63:
        return np.argsort(_keys(coords), kind="stable")
    composite = axes[0]
    for axis in (1, 2):
        composite = (composite << widths[axis]) | axes[axis]
    composite = (composite << index_bits) | np.arange(n)
    return np.sort(composite) & ((1 << index_bits) - 1)


def _overlap(lo: np.ndarray, hi: np.ndarray, i: np.ndarray, j: np.ndarray,
             lo2: np.ndarray | None = None, hi2: np.ndarray | None = None) -> np.ndarray:
    lo2 = lo if lo2 is None else lo2
    hi2 = hi if hi2 is None else hi2
    return np.all((lo[i] <= hi2[j]) & (lo2[j] <= hi[i]), axis=1)


def _owned(first_i: np.ndarray, first_j: np.ndarray) -> np.ndarray:
    """True where this cell holds the low corner of the two boxes' intersection.

    Both boxes overlap the cell, so along each axis the cell is at or above both lowest
    cells; it holds the corner exactly when it is the lowest cell of one of the two.
    """
    return (first_i | first_j) == 7


def self_pairs(lo: np.ndarray, hi: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """All overlapping pairs ``(i, j)``, ``i != j``, among one set of boxes."""
    body, coords, keys, bits = cell_entries(lo, hi, cell)
    order = _stable_order(coords)
    body, keys, bits = body[order], keys[order], bits[order]
    n = keys.shape[0]
    if n < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    new_run = np.empty(n, dtype=bool)
    new_run[0] = True
    new_run[1:] = keys[1:] != keys[:-1]
    run_id = np.cumsum(new_run) - 1
    run_end = np.append(np.nonzero(new_run)[0][1:], n)[run_id]
    partners = run_end - np.arange(n) - 1
    first = np.repeat(np.arange(n), partners)
    offset = np.arange(first.shape[0]) - np.repeat(np.cumsum(partners) - partners, partners)
    second = first + 1 + offset
    owned = np.nonzero(_owned(bits[first], bits[second]))[0]
    i, j = body[first[owned]], body[second[owned]]
    keep = _overlap(lo, hi, i, j)
    return i[keep], j[keep]


@dataclass
class StaticGrid:
    """Sorted cell entries of the finite static bodies, rebuilt only when statics change."""

    version: int
    cell: float
    rows: np.ndarray  # world rows of the statics in the grid
    lo: np.ndarray
    hi: np.ndarray
    keys: np.ndarray  # sorted
    entry_body: np.ndarray  # index into rows, aligned with keys
    bits: np.ndarray  # first-cell bits of the entries (see ``cell_entries``)
    large: np.ndarray  # indices into rows of statics too big for the grid

    @staticmethod
    def build(version: int, cell: float, rows: np.ndarray, lo: np.ndarray,
              hi: np.ndarray) -> StaticGrid:
        cells = np.prod(np.floor(hi / cell) - np.floor(lo / cell) + 1, axis=1)
        large = np.nonzero(cells > _LARGE_STATIC_CELLS)[0]
        small = np.nonzero(cells <= _LARGE_STATIC_CELLS)[0]
        body, _, keys, bits = cell_entries(lo[small], hi[small], cell)
        order = np.argsort(keys, kind="stable")
        return StaticGrid(version, cell, rows, lo, hi, keys[order], small[body[order]],
                          bits[order], large)

    def query(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pairs ``(mover index, static index into rows)`` with overlapping boxes."""
        body, _, keys, bits = cell_entries(lo, hi, self.cell)
        left = np.searchsorted(self.keys, keys, side="left")
        count = np.searchsorted(self.keys, keys, side="right") - left
        entry = np.repeat(left, count) + (
            np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count))
        q = np.repeat(np.arange(keys.shape[0]), count)
        i, j = body[q], self.entry_body[entry]
        keep = _overlap(lo, hi, i, j, self.lo, self.hi) & _owned(bits[q], self.bits[entry])
        i, j = i[keep], j[keep]
        if self.large.shape[0]:
            bi = np.repeat(np.arange(lo.shape[0]), self.large.shape[0])
            bj = np.tile(self.large, lo.shape[0])
            hit = _overlap(lo, hi, bi, bj, self.lo, self.hi)
            i, j = np.concatenate((i, bi[hit])), np.concatenate((j, bj[hit]))
        return i, j


def shape_aabbs(shape_type: np.ndarray, dims: np.ndarray, pos: np.ndarray,
                rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World boxes of spheres, capsules and boxes (planes and meshes get +-inf)."""
    # one pass for the spheres; the other kinds only where a world has them
    radius = np.where(shape_type == SPHERE, dims[:, 0], np.inf)
    ext = np.repeat(radius[:, None], pos.shape[1], axis=1)
    c = shape_type == CAPSULE
    if c.any():
        ext[c] = np.abs(rot[c, :, 2]) * dims[c, 1:2] + dims[c, 0:1]
    b = shape_type == BOX
    if b.any():
        ext[b] = np.einsum("mij,mj->mi", np.abs(rot[b]), dims[b])
    return pos - ext, pos + ext


def auto_cell_size(lo: np.ndarray, hi: np.ndarray, scale: float = 1.0) -> float:
    """A cell edge just above the 95th percentile of the movers' box sizes, times ``scale``.

    Most bodies then overlap at most 2 cells per axis. The value is rounded up to a
    multiple of 1/16 of its power of two so it rarely changes from step to step (a change
    rebuilds the static grid).
    """
    if lo.shape[0] == 0:
        return 1.0
    extent = hi - lo
    largest = np.maximum(np.maximum(extent[:, 0], extent[:, 1]), extent[:, 2])
    k = min(int(0.95 * largest.shape[0]), largest.shape[0] - 1)  # no full percentile sort
    size = scale * max(float(np.partition(largest, k)[k]), 1e-3)
    quantum = 2.0 ** np.floor(np.log2(size)) / 16.0
    return float(np.ceil(size / quantum) * quantum)

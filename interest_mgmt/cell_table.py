"""Entities bucketed once per tick in a dense table of fine cells (outdoors) and rooms (indoors).

The table is a counting sort: slot = ``cy * width + cx`` for an outdoor entity, ``n_cells + room``
for an indoor one; ``order`` lists entities by slot and ``start[s]:start[s + 1]`` is slot ``s``.
Because slots are row-major, a whole run of cells along x is *one* contiguous range of ``order``,
so a disc of interest costs one range per cell row instead of one per cell — this keeps the
matching cost proportional to the candidates, not to the cells they sit in.

The table spans only the bounding box of the outdoor entities; if that box would need more than
``_CELLS_PER_ENTITY`` cells per entity the cell size doubles until it does not, so memory stays
O(n) however sparse the world is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dve.interest_mgmt.errors import GridConfigError

_CELLS_PER_ENTITY = 8
_MIN_CELLS = 4096


@dataclass(frozen=True)
class TableGrid:
    """Where the cells are: ``width × height`` cells of ``cell_w × cell_h`` from ``origin``.

    A grid is kept from tick to tick while every outdoor entity stays inside it, so spans
    computed on it (below) stay valid too; ``asked`` is the cell size it was built for.
    """

    origin: np.ndarray  # (2,) world (x, y) of cell (0, 0)
    cell_w: float  # cell size along x (m)
    cell_h: float  # row height along y (m)
    width: int
    height: int
    asked: tuple[float, float]

    @property
    def n_cells(self) -> int:
        return self.width * self.height

    def holds(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        end = self.origin + np.array([self.width * self.cell_w, self.height * self.cell_h])
        return bool((lo >= self.origin).all() and (hi < end).all())

    def spans(self, centre: np.ndarray, sphere: np.ndarray, visual: np.ndarray,
              heading: np.ndarray, half_angle: np.ndarray, pad: float = 0.0) -> Spans:
        """Cell spans covering every outdoor entity an observer at ``centre`` may perceive.

        That region is a disc of radius ``sphere`` (every direction) joined with a sector of
        radius ``visual`` whose ground-plane directions lie within ``half_angle`` of ``heading``
        (radians; ``half_angle >= π`` means the whole disc), both grown by ``pad`` metres in
        every direction (so the spans stay valid while the observer moves less than ``pad``).
        Per cell row the x span is the hull of the disc's chord and of the sector's part: the
        visual disc's chord clipped to the sector's bounding box (a superset of the sector).
        """
        tiny = 1e-9  # no entity lost to rounding on a cell border
        s = (sphere + pad) * (1.0 + tiny) + tiny
        v = np.maximum((visual + pad) * (1.0 + tiny) + tiny, s)
        cy = centre[:, 1] - self.origin[1]
        row_lo = np.clip(np.floor((cy - v) / self.cell_h), 0, self.height - 1).astype(np.int64)
        row_hi = np.clip(np.floor((cy + v) / self.cell_h), 0, self.height - 1).astype(np.int64)
        n_rows = int((row_hi - row_lo).max(initial=-1)) + 1
        rows = row_lo[:, None] + np.arange(n_rows)
        valid = rows <= row_hi[:, None]
        np.minimum(rows, row_hi[:, None], out=rows)
        # the row strip relative to the centre (m), and its nearest y to it
        y_lo = rows * self.cell_h - cy[:, None]
        y_hi = y_lo + self.cell_h
        gap2 = np.maximum(np.maximum(y_lo, -y_hi), 0.0) ** 2
        s_half = np.sqrt(np.maximum(s[:, None] ** 2 - gap2, 0.0))
        s_valid = s[:, None] ** 2 >= gap2
        v_half2 = v[:, None] ** 2 - gap2
        v_half = np.sqrt(np.maximum(v_half2, 0.0))
        box = sector_box(visual * (1.0 + tiny) + tiny, heading, half_angle + 1e-6)
        box += pad * np.array([-1.0, 1.0, -1.0, 1.0])
        w_lo = np.maximum(box[:, 0:1], -v_half)
        w_hi = np.minimum(box[:, 1:2], v_half)
        w_valid = (w_lo <= w_hi) & (v_half2 >= 0) & (y_hi >= box[:, 2:3]) & (y_lo <= box[:, 3:4])
        x_lo = np.where(w_valid, np.where(s_valid, np.minimum(w_lo, -s_half), w_lo), -s_half)
        x_hi = np.where(w_valid, np.where(s_valid, np.maximum(w_hi, s_half), w_hi), s_half)
        valid &= w_valid | s_valid
        cx = (centre[:, 0:1] - self.origin[0]) / self.cell_w
        col_lo = np.clip(np.floor(cx + x_lo / self.cell_w), 0, self.width - 1).astype(np.int64)
        col_hi = np.clip(np.floor(cx + x_hi / self.cell_w), 0, self.width - 1).astype(np.int64)
        base = rows * self.width
        return Spans(base + col_lo, base + col_hi + 1, valid)


@dataclass(frozen=True)
class Spans:
    """Per observer row, up to k runs of cells ``first_cell[i, j] .. end_cell[i, j] - 1``."""

    first_cell: np.ndarray  # (m, k) cell index (row-major)
    end_cell: np.ndarray
    valid: np.ndarray  # (m, k) bool

    def widen(self, k: int) -> Spans:
        """The same spans with room for ``k`` runs per row (padding is invalid)."""
        if k <= self.valid.shape[1]:
            return self
        extra = k - self.valid.shape[1]
        m = len(self.valid)
        return Spans(np.hstack([self.first_cell, np.zeros((m, extra), np.int64)]),
                     np.hstack([self.end_cell, np.zeros((m, extra), np.int64)]),
                     np.hstack([self.valid, np.zeros((m, extra), bool)]))


@dataclass(frozen=True)
class CellTable:
    """Entities sorted by slot; ``start`` (n_slots + 1,) indexes ``order``."""

    order: np.ndarray
    start: np.ndarray
    grid: TableGrid

    def position_of(self, entities: np.ndarray) -> np.ndarray:
        """Where each entity sits in ``order``."""
        at = np.empty(len(self.order), np.int64)
        at[self.order] = np.arange(len(self.order))
        return at[entities]

    def room_ranges(self, rooms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(first sorted position, count) of the entities in each given room."""
        first = self.start[self.grid.n_cells + rooms]
        return first, self.start[self.grid.n_cells + rooms + 1] - first

    def resolve(self, spans: Spans) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(owner row, first position, count) of every non-empty span."""
        first = self.start[spans.first_cell]
        count = self.start[spans.end_cell] - first
        at = np.flatnonzero(spans.valid & (count > 0))
        return at // spans.valid.shape[1], np.take(first, at), np.take(count, at)


def sector_box(radius: np.ndarray, heading: np.ndarray, half_angle: np.ndarray) -> np.ndarray:
    """(m, 4) bounding boxes ``x_lo, x_hi, y_lo, y_hi`` of sectors with apex at the origin.

    The corners of a sector's box are among its apex, its two arc ends and the arc's points
    due +x, +y, −x and −y that lie inside the arc; a half-angle of π (or more) is the disc.
    """
    x0, x1 = radius * np.cos(heading - half_angle), radius * np.cos(heading + half_angle)
    y0, y1 = radius * np.sin(heading - half_angle), radius * np.sin(heading + half_angle)
    zero = np.zeros_like(radius)
    box = np.column_stack([np.minimum(np.minimum(x0, x1), zero),
                           np.maximum(np.maximum(x0, x1), zero),
                           np.minimum(np.minimum(y0, y1), zero),
                           np.maximum(np.maximum(y0, y1), zero)])
    # due −x, +x, −y, +y is inside the arc when its cosine to the heading is large enough
    c, s = np.cos(heading), np.sin(heading)
    toward = np.column_stack([-c, c, -s, s])
    sign = np.array([-1.0, 1.0, -1.0, 1.0])
    r = radius[:, None]
    inside = toward >= np.cos(np.minimum(half_angle, np.pi))[:, None] - 1e-9
    return np.where(inside, sign * r, box) + sign * (1e-6 * r)


def fit_grid(xy: np.ndarray, outdoor: np.ndarray, cell_w: float, cell_h: float,
             previous: TableGrid | None = None) -> TableGrid:
    """A grid over the outdoor entities: ``previous`` if it still holds them all (so spans
    on it stay valid), else a new one with a margin of two rows all round."""
    if not (cell_w > 0 and cell_h > 0):
        raise GridConfigError(f"match cell sizes must be positive, got {cell_w}, {cell_h}")
    x, y = xy[:, 0], xy[:, 1]
    if not outdoor.all():
        x, y = x[outdoor], y[outdoor]
    lo = np.array([x.min(), y.min()]) if len(x) else np.zeros(2)
    hi = np.array([x.max(), y.max()]) if len(x) else np.zeros(2)
    if previous is not None and previous.asked == (cell_w, cell_h) and previous.holds(lo, hi):
        return previous
    asked = (cell_w, cell_h)
    margin = 2.0 * cell_h
    lo, span = lo - margin, hi - lo + 2 * margin
    limit = max(_CELLS_PER_ENTITY * len(xy), _MIN_CELLS)
    while True:
        width, height = (np.floor(span / [cell_w, cell_h]).astype(np.int64) + 1).tolist()
        if width * height <= limit:
            return TableGrid(lo, cell_w, cell_h, width, height, asked)
        cell_w, cell_h = 2.0 * cell_w, 2.0 * cell_h


def build_cell_table(xy: np.ndarray, rooms: np.ndarray, n_rooms: int, grid: TableGrid,
                     hint: np.ndarray | None = None) -> CellTable:
    """Bucket entities at ground positions ``xy`` (n, 2); ``rooms`` is -1 for outdoor ones.

    Cells are ``cell_w`` wide (x) and ``cell_h`` high (y): rows cost one range each, so tall
    rows of narrow cells keep both the range count and the wasted candidates low. ``hint`` is
    last tick's ``order``: few entities change cells per tick, so the slots in that order are
    nearly sorted and a stable (run-detecting) sort of them costs about half a fresh sort.
    """
    n = len(xy)
    cx = np.minimum(((xy[:, 0] - grid.origin[0]) / grid.cell_w).astype(np.int64), grid.width - 1)
    cy = np.minimum(((xy[:, 1] - grid.origin[1]) / grid.cell_h).astype(np.int64),
                    grid.height - 1)
    n_cells = grid.n_cells
    slot = np.where(rooms < 0, cy * grid.width + cx, n_cells + rooms)
    if hint is not None and len(hint) == n:
        order = hint[np.argsort(slot[hint], kind="stable")]
    else:
        order = np.argsort(slot, kind="stable")
    start = np.zeros(n_cells + n_rooms + 1, np.int64)
    np.cumsum(np.bincount(slot, minlength=n_cells + n_rooms), out=start[1:])
    return CellTable(order, start, grid)


def expand(first: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Concatenate ``arange(f, f + c)`` of every range (positions into ``CellTable.order``)."""
    before = np.cumsum(count) - count
    return np.arange(int(before[-1] + count[-1]) if len(count) else 0) + np.repeat(
        first - before, count)

"""One row-aligned table for every per-entity column: capacity, swap-remove, id <-> row.

The world's physics, the dead-reckoning publisher and the server's DIS metadata all keep one
row per entity, and their rows must stay aligned: a row added or removed in one must be added
or removed in all, in the same order. Instead of each keeping its own arrays (and its own copy
of the swap-remove), each registers a column group on one :class:`RowTable` (the ECS manner:
the table owns the rows, subsystems own columns, systems run over ``[:count]``), and every
add, remove and growth applies to all groups at once.

Rows are dense (``0 .. count-1``) so the hot paths slice ``[:count]`` and stay vectorised.
Ids are handed out once (or given by the caller) and map to rows both ways; removing rows
moves the surviving last rows into the holes, in order, which changes row indices but no id.
Storage grows geometrically, so appends are amortised O(1).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from dve.sim.errors import SimError

#: A column: dtype, the shape of one row's value, and the value new rows get. A ``ROWS``
#: entry in the shape puts the row axis there instead of first (a ``(3, ROWS, 3)`` column is
#: three contiguous ``(N, 3)`` blocks, for code that works on one block at a time).
ColumnSpec = tuple[Any, tuple[Any, ...], Any]
#: Marks the row axis in a :data:`ColumnSpec` shape.
ROWS = None


class TableError(SimError):
    """A table misused: a group registered twice, ids already in use, rows out of range."""


def _shape(spec: ColumnSpec) -> tuple[tuple[Any, ...], int]:
    """The storage shape (``ROWS`` where the rows go) and the row axis of a column."""
    shape = tuple(spec[1])
    if ROWS not in shape:
        return (ROWS, *shape), 0
    return shape, shape.index(ROWS)


def _allocate(spec: ColumnSpec, capacity: int) -> np.ndarray:
    shape, _ = _shape(spec)
    column = np.empty(tuple(capacity if d is ROWS else d for d in shape), dtype=spec[0])
    column[...] = spec[2]
    return column


class ColumnGroup:
    """The columns one subsystem registered on a table.

    ``storage`` holds the full-capacity arrays (they are replaced when the table grows, so
    keep the group, never an array); ``group[name]`` is the live rows ``[:count]``, a
    writable view.
    """

    def __init__(self, table: RowTable, columns: Mapping[str, ColumnSpec]) -> None:
        self.table = table
        self.specs = dict(columns)
        #: Per column, the index prefix that reaches its row axis.
        self._lead = {name: (slice(None),) * _shape(spec)[1] for name, spec in self.specs.items()}
        self.storage = {name: _allocate(spec, table.capacity) for name, spec in self.specs.items()}

    def __getitem__(self, name: str) -> np.ndarray:
        return self.storage[name][(*self._lead[name], slice(0, self.table.count))]

    def __setitem__(self, name: str, value: Any) -> None:
        self.storage[name][(*self._lead[name], slice(0, self.table.count))] = value

    def _reset(self, rows: np.ndarray) -> None:
        """Give ``rows`` the columns' fill values (rows being added)."""
        for name, (_, _, fill) in self.specs.items():
            self.storage[name][(*self._lead[name], rows)] = fill

    def _move(self, holes: np.ndarray, movers: np.ndarray) -> None:
        for name, column in self.storage.items():
            lead = self._lead[name]
            column[(*lead, holes)] = column[(*lead, movers)]

    def _grow(self, capacity: int, count: int) -> None:
        for name, spec in self.specs.items():
            column = _allocate(spec, capacity)
            live = (*self._lead[name], slice(0, count))
            column[live] = self.storage[name][live]
            self.storage[name] = column


class Column:
    """Descriptor exposing one column of an owner's :class:`ColumnGroup` (the instance
    attribute named ``group``) as the live rows' writable view; assigning writes in place,
    so every holder of the table sees the values. For columns whose rows come first."""

    def __init__(self, group: str) -> None:
        self.group = group

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: Any, owner: type | None = None) -> Any:
        if obj is None:
            return self
        group = obj.__dict__[self.group]
        return group.storage[self.name][: group.table.count]

    def __set__(self, obj: Any, value: Any) -> None:
        group = obj.__dict__[self.group]
        group.storage[self.name][: group.table.count] = value


class RowTable:
    """Dense rows, their ids, and the column groups registered on them."""

    def __init__(self, capacity: int = 64) -> None:
        self.count = 0
        self.capacity = 0
        #: Bumped by every add and remove: views of the live rows taken at another version
        #: are stale (a holder may cache views while it is unchanged).
        self.version = 0
        self._groups: dict[str, ColumnGroup] = {}
        self._id = np.full(0, -1, np.int64)
        self._row_of_id = np.full(1, -1, np.int64)  # never empty: ``find`` gathers from it
        self._next_id = 0
        self._reserve(max(1, capacity))

    def __len__(self) -> int:
        return self.count

    # ------------------------------------------------------------------ columns
    def register(self, name: str, columns: Mapping[str, ColumnSpec]) -> ColumnGroup:
        """Add a column group; rows already in the table get the columns' fill values."""
        if name in self._groups:
            raise TableError(f"column group {name!r} is registered already")
        group = self._groups[name] = ColumnGroup(self, columns)
        return group

    def group(self, name: str) -> ColumnGroup:
        return self._groups[name]

    # ------------------------------------------------------------------ ids
    @property
    def ids(self) -> np.ndarray:
        """The id of every live row (a view: do not write)."""
        return self._id[: self.count]

    @property
    def next_id(self) -> int:
        """The id the next row added without an explicit id gets (ids are never reused)."""
        return self._next_id

    def find(self, ids: int | Sequence[int] | np.ndarray) -> np.ndarray:
        """Rows of ``ids``, -1 where an id has no row (vectorised)."""
        ids = np.atleast_1d(np.asarray(ids, dtype=np.int64))
        bad = (ids < 0) | (ids >= self._row_of_id.shape[0])
        return np.where(bad, -1, self._row_of_id[np.where(bad, 0, ids)])

    def alive(self, ids: int | Sequence[int] | np.ndarray) -> np.ndarray:
        """Which of ``ids`` have a row."""
        return self.find(ids) >= 0

    def __contains__(self, row_id: int) -> bool:
        return 0 <= row_id < self._row_of_id.shape[0] and self._row_of_id[row_id] >= 0

    # ------------------------------------------------------------------ rows
    def _reserve(self, needed: int) -> None:
        """Make room for ``needed`` rows, doubling so appends stay amortised O(1)."""
        if needed <= self.capacity:
            return
        capacity = max(needed, 2 * self.capacity, 1)
        ids = np.full(capacity, -1, np.int64)
        ids[: self.count] = self._id[: self.count]
        self._id = ids
        for group in self._groups.values():
            group._grow(capacity, self.count)
        self.capacity = capacity

    def add(self, n: int, ids: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """Append ``n`` rows (every group's fill values) and return them; they take fresh
        ids, or ``ids`` (unique and not in use)."""
        if ids is None:
            ids = np.arange(self._next_id, self._next_id + n, dtype=np.int64)
        else:
            ids = np.asarray(ids, dtype=np.int64).reshape(-1)
            if (ids.shape[0] != n or np.any(ids < 0) or np.unique(ids).shape[0] != n
                    or np.any(self.alive(ids))):
                raise TableError(f"ids {ids.tolist()} are not {n} unused ids")
        self._reserve(self.count + n)
        rows = np.arange(self.count, self.count + n)
        self._next_id = max(self._next_id, int(ids.max(initial=-1)) + 1)
        if self._row_of_id.shape[0] < self._next_id:
            grown = np.full(max(self._next_id, 2 * self._row_of_id.shape[0]), -1, np.int64)
            grown[: self._row_of_id.shape[0]] = self._row_of_id
            self._row_of_id = grown
        self._row_of_id[ids] = rows
        self._id[rows] = ids
        for group in self._groups.values():
            group._reset(rows)
        self.count += n
        self.version += 1
        return rows

    def remove(self, rows: int | Sequence[int] | np.ndarray) -> None:
        """Remove rows from every group at once: the surviving last rows move into the holes
        below the new count, in order (replays and tests depend on that order)."""
        rows = np.unique(np.atleast_1d(np.asarray(rows, dtype=np.int64)))
        if rows.shape[0] and (rows[0] < 0 or rows[-1] >= self.count):
            raise TableError(f"rows {rows.tolist()} are not all in 0..{self.count - 1}")
        self._row_of_id[self._id[rows]] = -1
        keep = np.ones(self.count, dtype=bool)
        keep[rows] = False
        new_count = self.count - rows.shape[0]
        holes = rows[rows < new_count]
        movers = np.flatnonzero(keep[new_count:]) + new_count
        self._id[holes] = self._id[movers]
        for group in self._groups.values():
            group._move(holes, movers)
        self._row_of_id[self._id[holes]] = holes
        self.count = new_count
        self.version += 1

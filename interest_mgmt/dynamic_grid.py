"""A dynamic grid for multicast groups: crowded cells split into quadrants (Boukerche & Roy).

A plain grid fails when a crowd gathers in one cell: that cell's group carries everyone, and
every subscriber near it receives everything. Here a grid cell holding more than ``split_at``
entities splits into 2×2 sub-cells, and again (up to ``max_level``) while the sub-cells stay
crowded: level L cuts the cell into 2^L × 2^L sub-cells, each with its own group from a hashed
split pool. A subscriber joins, in a split cell, only the sub-cells within its join radius of
itself (a disc), instead of the whole cell.

Hysteresis on the level keeps groups stable: a cell goes one level up when its count exceeds
``split_at · 4^L`` and back down from level L only when the count falls below half of what it
took to get there (``split_at · 4^(L−1) / 2``), so a count hovering at a threshold does not
thrash splits and merges. Only split cells are stored (sorted keys and levels). Sub-cell
groups are numbered from ``offset`` on (after the grid and room groups).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dve.interest_mgmt.csr import expand_ranges
from dve.interest_mgmt.errors import GridConfigError
from dve.interest_mgmt.grid import GridSpec
from dve.interest_mgmt.groups import GroupPool


@dataclass(frozen=True)
class SplitPolicy:
    """When a cell splits, how deep, and which pool the sub-cells' groups come from."""

    split_at: int = 32
    max_level: int = 2
    pool: GroupPool = field(default_factory=lambda: GroupPool("239.255.3.0/24",
                                                              mapping="hashed"))

    def __post_init__(self) -> None:
        if self.split_at < 1 or not 1 <= self.max_level <= 3:
            raise GridConfigError(f"bad split policy {self}")


class CellSplits:
    """The split level of every crowded cell of one 2D grid, updated once per tick."""

    def __init__(self, grid: GridSpec, policy: SplitPolicy) -> None:
        if grid.dims != 2:
            raise GridConfigError("a dynamic grid splits ground-plane (2D) cells")
        self.grid = grid
        self.policy = policy
        self.keys = np.zeros(0, np.int64)  # packed cell keys of split cells, sorted
        self.levels = np.zeros(0, np.int64)
        self.touched = np.zeros(0, np.int64)  # cells split now or last tick (sorted keys)

    def update(self, cells: np.ndarray) -> None:
        """Recount the entities per cell (``cells`` (n, 2) integer coordinates)."""
        keys, counts = self._crowded(cells)
        level = self.level_of_keys(keys)
        up = counts > self.policy.split_at * 4.0**level
        down = counts < self.policy.split_at * 4.0 ** (level - 1) / 2
        level = np.clip(level + up - (down & (level > 0)), 0, self.policy.max_level)
        split = level > 0
        previous = self.keys
        self.keys, self.levels = keys[split], level[split]
        self.touched = np.union1d(previous, self.keys)

    def _crowded(self, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sorted keys and counts of the cells that are split now or hold more than
        ``split_at`` entities (the only ones whose level can change)."""
        if len(cells) == 0:
            return self.keys, np.zeros(len(self.keys), np.int64)
        cx, cy = np.ascontiguousarray(cells[:, 0]), np.ascontiguousarray(cells[:, 1])
        lo = np.array([cx.min(), cy.min()])
        shape = np.array([cx.max(), cy.max()]) - lo + 1
        if shape[0] * shape[1] > 4 * len(cells) + 4096:  # sparse world: sort instead
            keys, counts = np.unique(self.grid.keys(cells), return_counts=True)
            interesting = (counts > self.policy.split_at) | np.isin(keys, self.keys)
            return keys[interesting], counts[interesting]
        dense = np.bincount((cx - lo[0]) * shape[1] + (cy - lo[1]),
                            minlength=int(shape[0] * shape[1]))
        full = np.flatnonzero(dense > self.policy.split_at)
        full_cells = np.column_stack([full // shape[1] + lo[0], full % shape[1] + lo[1]])
        keys = np.union1d(self.grid.keys(full_cells), self.keys)
        if len(self.keys) == 0:
            return keys, dense[full]
        rel = self.grid.cells_of_keys(keys) - lo
        inside = ((rel >= 0) & (rel < shape)).all(axis=1)
        counts = np.zeros(len(keys), np.int64)
        counts[inside] = dense[rel[inside, 0] * shape[1] + rel[inside, 1]]
        return keys, counts

    def level_of_keys(self, keys: np.ndarray) -> np.ndarray:
        if len(self.keys) == 0:
            return np.zeros(len(keys), np.int64)
        at = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        return np.where(self.keys[at] == keys, self.levels[at], 0)

    def leaf_groups(self, units: np.ndarray, base_pool: GroupPool, offset: int) -> np.ndarray:
        """Group of each position (cell units): its sub-cell's if its cell is split."""
        cells = np.floor(units).astype(np.int64)
        level = self.level_of_keys(self.grid.keys(cells))
        groups = base_pool.group_of_cells(cells)
        split = np.flatnonzero(level > 0)
        if len(split):
            scale = 2.0 ** level[split][:, None]
            sub = np.floor((units[split] - cells[split]) * scale).astype(np.int64)
            groups[split] = offset + self._sub_groups(cells[split], level[split], sub)
        return groups

    def region_groups(self, units: np.ndarray, radius: float, base_pool: GroupPool,
                      offset: int) -> tuple[np.ndarray, np.ndarray]:
        """(owner, group) of every group within ``radius`` cells of each position.

        Unsplit cells of the square region count whole (the NPSNET rule); a split cell adds
        only its sub-cells whose box comes within ``radius`` of the position (L2, cell units).
        """
        cells, valid = self.grid.region(units, radius)
        owner = np.broadcast_to(np.arange(len(units))[:, None], valid.shape)[valid]
        cells = cells[valid]
        level = self.level_of_keys(self.grid.keys(cells))
        whole = level == 0
        owners = [owner[whole]]
        groups = [base_pool.group_of_cells(cells[whole])]
        split = np.flatnonzero(~whole)
        if len(split):
            sub_at, pair = expand_ranges(np.zeros(len(split), np.int64), 4 ** level[split])
            lv = level[split][pair]
            side = 2**lv
            sub = np.column_stack([sub_at // side, sub_at % side])
            lo = cells[split][pair] + sub / side[:, None]
            gap = np.maximum(np.maximum(lo - units[owner[split][pair]],
                                        units[owner[split][pair]] - (lo + 1.0 / side[:, None])),
                             0.0)
            near = (gap**2).sum(axis=1) <= radius**2
            owners.append(owner[split][pair][near])
            groups.append(offset + self._sub_groups(cells[split][pair][near], lv[near],
                                                    sub[near]))
        return np.concatenate(owners), np.concatenate(groups)

    def _sub_groups(self, cells: np.ndarray, level: np.ndarray, sub: np.ndarray) -> np.ndarray:
        """Split-pool group of sub-cell ``sub`` of ``cells`` at ``level`` (stable hash)."""
        code = np.column_stack([cells, level, sub[:, 0] * 8 + sub[:, 1]])
        return self.policy.pool.group_of_cells(code)

"""NPSNET-style grid multicast: entities publish to their cell's group, subscribers join the
groups of the cells around them with hysteresis (join at radius r, leave past r + margin)."""

from __future__ import annotations

import numpy as np

from dve.interest_mgmt.grid import GridSpec
from dve.interest_mgmt.groups import GroupPool
from dve.interest_mgmt.keysets import HysteresisMembership, MembershipChanges


def region_group_keys(grid: GridSpec, pool: GroupPool, membership: HysteresisMembership,
                      units: np.ndarray, rows: np.ndarray, radius: float) -> np.ndarray:
    """Membership keys of the groups of all cells within ``radius`` cells of each subscriber."""
    cells, valid = grid.region(units, radius)
    groups = pool.group_of_cells(cells)
    return membership.encode(np.broadcast_to(rows[:, None], groups.shape)[valid], groups[valid])


class GridGroups:
    """Group join/leave bookkeeping for a fixed set of subscribers on one grid."""

    def __init__(self, grid: GridSpec, pool: GroupPool, n_subscribers: int,
                 radius_cells: float = 2.0, margin_cells: float = 0.5) -> None:
        self.grid = grid
        self.pool = pool
        self.radius = radius_cells
        self.margin = margin_cells
        self.membership = HysteresisMembership(n_subscribers, pool.size)


    def update(self, positions: np.ndarray, active: np.ndarray | None = None) -> MembershipChanges:
        """Joins and leaves for subscribers at ``positions`` (one row each).

        ``active`` masks the subscribers this grid is responsible for (e.g. those outdoors);
        inactive ones want nothing and so leave every grid group.
        """
        units = self.grid.to_cell_units(positions)
        rows = np.arange(len(units))
        if active is not None:
            units, rows = units[active], rows[active]
        want = region_group_keys(self.grid, self.pool, self.membership, units, rows, self.radius)
        keep = region_group_keys(self.grid, self.pool, self.membership, units, rows,
                                 self.radius + self.margin)
        return self.membership.update(want, keep)

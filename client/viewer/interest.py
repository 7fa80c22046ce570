"""The viewer's multicast groups: everything a camera over the focus can see.

An avatar's :class:`CellMembership` follows what the avatar perceives: grid groups while it
is outdoors, the room groups its room can see and hear while it is indoors. A camera above
the world looks through roofs and walls, so the viewer joins the union instead: the group
of every grid cell within the view radius (walls and anything between rooms publish there)
and of every room that reaches into that radius. Like the avatar's, it joins at the radius
and leaves only past radius + margin, so a camera moving to and fro does not flap.
"""

from __future__ import annotations

import numpy as np

from dve.client.membership import CellMembership, MembershipChange
from dve.interest_mgmt.building import Building


class ViewMembership:
    """Drop-in for :class:`CellMembership` (``update``, ``subscribed``) seen from above."""

    def __init__(self, base: CellMembership, building: Building | None,
                 previous: ViewMembership | None = None) -> None:
        self.base = base
        self.config = base.config
        self.building = building
        # what is joined already: base's groups, and those of the membership before a rejoin
        joined = [base.subscribed()] + ([previous.subscribed()] if previous is not None else [])
        self._joined = np.unique(np.concatenate(joined)).astype(np.int64)

    def cells(self, position: np.ndarray, radius_cells: float | None = None) -> np.ndarray:
        """``(k, 2)`` grid cells within ``radius_cells`` (default: the view radius)."""
        grid = self.config.grid
        radius = self.config.radius_cells if radius_cells is None else radius_cells
        units = grid.to_cell_units(np.asarray(position, np.float64).reshape(1, 3))
        cells, valid = grid.region(units, radius)
        return cells[0][valid[0]]

    def _groups(self, position: np.ndarray, radius_cells: float) -> np.ndarray:
        cfg = self.config
        groups = [cfg.grid_pool.group_of_cells(self.cells(position, radius_cells))]
        if self.building is not None:
            reach = radius_cells * cfg.grid.cell_size
            where = np.asarray(position, np.float64).reshape(3)[:2]
            gap = np.maximum(np.maximum(self.building.room_lo[:, :2] - where,
                                        where - self.building.room_hi[:, :2]), 0.0)
            rooms = np.flatnonzero(np.hypot(gap[:, 0], gap[:, 1]) <= reach)
            groups.append(cfg.grid_pool.size + rooms % cfg.room_pool.size)
        return np.unique(np.concatenate(groups)).astype(np.int64)

    def update(self, position: np.ndarray | tuple[float, float, float]) -> MembershipChange:
        """Joins and leaves for a camera over ``position``."""
        where = np.asarray(position, np.float64)
        want = self._groups(where, self.config.radius_cells)
        keep = self._groups(where, self.config.radius_cells + self.config.margin_cells)
        joined = np.union1d(np.intersect1d(self._joined, keep), want)
        endpoint = self.base.manager.endpoint
        joins = [endpoint(int(g)) for g in np.setdiff1d(joined, self._joined)]
        leaves = [endpoint(int(g)) for g in np.setdiff1d(self._joined, joined)]
        self._joined = joined
        return MembershipChange(joins, leaves, tuple(int(g) for g in joined))

    def subscribed(self) -> np.ndarray:
        return self._joined

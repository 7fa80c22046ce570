"""Which cell groups to be in: interest management's grid groups with hysteresis.

The Welcome's group plan says how the server maps grid cells to multicast groups
(``cell_size``, a pool of ``group_count`` addresses from ``group_base`` on ``port``). The
client rebuilds the same :class:`GroupPool` and asks :class:`GridGroups` which groups the
cells within its view radius use: joined at that radius, left only past radius + margin,
so an avatar pacing along a cell border does not flap its memberships.
"""

from __future__ import annotations

import ipaddress
import math
from dataclasses import dataclass

import numpy as np

from dve.interest_mgmt.errors import GroupPoolError
from dve.interest_mgmt.grid import GridSpec
from dve.interest_mgmt.grid_groups import GridGroups
from dve.interest_mgmt.groups import GroupPool
from dve.protocol.extension import GroupPlan

from .errors import GroupPlanError


def pool_of(plan: GroupPlan) -> GroupPool:
    """The group pool a plan describes: ``group_base`` is a CIDR block or its first address.

    ``group_count`` must match the block (a bare address takes the block of that size).
    """
    count = int(plan.group_count)
    try:
        if "/" in plan.group_base:
            network = ipaddress.IPv4Network(plan.group_base)
        else:
            if count < 1 or count & (count - 1):
                raise GroupPlanError(f"group_count {count} is not a power of two")
            prefix = 32 - (count.bit_length() - 1)
            network = ipaddress.IPv4Network(f"{plan.group_base}/{prefix}")
        pool = GroupPool(str(network), port=int(plan.port))
    except (ValueError, GroupPoolError) as exc:
        raise GroupPlanError(f"group plan {plan}: {exc}") from exc
    if pool.size != count:
        raise GroupPlanError(f"group plan says {count} groups, {plan.group_base} holds {pool.size}")
    return pool


@dataclass(frozen=True)
class MembershipChange:
    """Groups (address, port) to join and to leave, and the group indices now subscribed."""

    joins: list[tuple[str, int]]
    leaves: list[tuple[str, int]]
    subscribed: tuple[int, ...]

    def __bool__(self) -> bool:
        return bool(self.joins or self.leaves)


class CellMembership:
    """One subscriber's grid groups around a moving position."""

    def __init__(self, plan: GroupPlan, view_radius: float, margin_cells: float = 0.5) -> None:
        self.pool = pool_of(plan)
        radius_cells = max(1.0, math.ceil(view_radius / plan.cell_size))
        self.groups = GridGroups(GridSpec(plan.cell_size), self.pool, 1,
                                 radius_cells=radius_cells, margin_cells=margin_cells)

    def update(self, position: np.ndarray | tuple[float, float, float]) -> MembershipChange:
        """Joins and leaves for the subscriber now at ``position``."""
        changes = self.groups.update(np.asarray(position, np.float64).reshape(1, 3))
        joins = [self.pool.endpoint(int(g)) for g in changes.joins.row(0)]
        leaves = [self.pool.endpoint(int(g)) for g in changes.leaves.row(0)]
        return MembershipChange(joins, leaves, tuple(int(k) for k in self.subscribed()))

    def subscribed(self) -> np.ndarray:
        """Group indices currently joined."""
        return self.groups.membership.groups_of(0)

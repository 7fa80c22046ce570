"""Which multicast groups to be in: interest management's grid and room groups.

The Welcome's group plan says how the server maps grid cells to multicast groups
(``cell_size``, a pool of ``group_count`` groups at ``group_base`` on ``port``) and rooms of
the world's building to its room pool (``room_count`` groups at ``room_base``): the client
takes both from the plan, never from a default of its own. The client rebuilds the
server's :class:`InterestManager` for one subscriber, itself, and
follows its joins and leaves: grid groups joined at the view radius and left only past
radius + margin, room groups by what the room can see and hear, with the room margin, so
an avatar pacing along a border or a doorway does not flap its memberships.
"""

from __future__ import annotations

import ipaddress
import math
from dataclasses import dataclass

import numpy as np

from dve.client.errors import GroupPlanError
from dve.interest_mgmt.awareness import AwarenessProfile
from dve.interest_mgmt.building import Building
from dve.interest_mgmt.errors import GroupPoolError
from dve.interest_mgmt.grid import GridSpec
from dve.interest_mgmt.groups import GroupPool
from dve.interest_mgmt.manager import InterestConfig, InterestManager
from dve.protocol.extension import GroupPlan

_IDENTITY = np.array([[0.0, 0.0, 0.0, 1.0]])


def pool_of(plan: GroupPlan) -> GroupPool:
    """The grid pool a plan describes (see :func:`_pool`)."""
    return _pool(plan, "group", plan.group_base, int(plan.group_count))


def room_pool_of(plan: GroupPlan) -> GroupPool:
    """The room pool a plan describes (see :func:`_pool`)."""
    return _pool(plan, "room", plan.room_base, int(plan.room_count))


def _pool(plan: GroupPlan, what: str, base: str, count: int) -> GroupPool:
    """A pool of the plan: ``base`` is a CIDR block or its first address, and ``count``
    must match the block (a bare address takes the block of that size)."""
    try:
        if "/" in base:
            network = ipaddress.IPv4Network(base)
        else:
            if count < 1 or count & (count - 1):
                raise GroupPlanError(f"{what}_count {count} is not a power of two")
            prefix = 32 - (count.bit_length() - 1)
            network = ipaddress.IPv4Network(f"{base}/{prefix}")
        pool = GroupPool(str(network), port=int(plan.port))
    except (ValueError, GroupPoolError) as exc:
        raise GroupPlanError(f"group plan {plan}: {exc}") from exc
    if pool.size != count:
        raise GroupPlanError(f"group plan says {count} {what} groups, {base} holds {pool.size}")
    return pool


@dataclass(frozen=True)
class MembershipChange:
    """Groups (address, port) to join and to leave, and the global group ids now joined."""

    joins: list[tuple[str, int]]
    leaves: list[tuple[str, int]]
    subscribed: tuple[int, ...]

    def __bool__(self) -> bool:
        return bool(self.joins or self.leaves)


class CellMembership:
    """One subscriber's grid (and, given the building, room) groups around a position."""

    def __init__(self, plan: GroupPlan, view_radius: float, margin_cells: float = 0.5,
                 building: Building | None = None) -> None:
        grid_pool, rooms = pool_of(plan), room_pool_of(plan)
        radius_cells = max(1, math.ceil(view_radius / plan.cell_size))
        self.config = InterestConfig(grid=GridSpec(plan.cell_size), grid_pool=grid_pool,
                                     room_pool=rooms, radius_cells=radius_cells,
                                     margin_cells=margin_cells)
        self.manager = InterestManager(self.config, building, np.array([0]))
        reach = min(view_radius, radius_cells * plan.cell_size)
        self.profile = AwarenessProfile.uniform(1, (reach,) * 4, (reach,) * 4, (reach,) * 4)

    def update(self, position: np.ndarray | tuple[float, float, float]) -> MembershipChange:
        """Joins and leaves for the subscriber now at ``position``."""
        where = np.asarray(position, np.float64).reshape(1, 3)
        changes = self.manager.update(where, _IDENTITY, self.profile).changes
        joins = [self.manager.endpoint(int(g)) for g in changes.joins.row(0)]
        leaves = [self.manager.endpoint(int(g)) for g in changes.leaves.row(0)]
        return MembershipChange(joins, leaves, tuple(int(g) for g in self.subscribed()))

    def subscribed(self) -> np.ndarray:
        """Global group ids currently joined (grid groups first, then room groups)."""
        return self.manager.membership.groups_of(0)

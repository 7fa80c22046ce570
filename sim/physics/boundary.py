"""The world boundary: the axis-aligned box a body must stay inside to remain in the world.

Why: a body that rolls, slides or is thrown out of the place the world describes is seen by
no client, stays in no room and still costs every tick; the server removes what leaves the
box (with a Remove Entity PDU). A world file may give the box (``[boundary]``); otherwise it
is derived from the world's extent: the box around every room, every finite body (its
bounding box at load), every mesh's triangles and every body's position, grown on every side
by half its largest side and at least :data:`MIN_MARGIN`. Infinite planes add only their
position.

Sans-I/O and cheap: :meth:`Boundary.holds` is the per-tick test (two reductions over the
position column), :meth:`Boundary.outside` the per-body mask for the rare tick that fails it.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from dve.sim import quat
from dve.sim.physics.broadphase import shape_aabbs
from dve.sim.physics.world import World

#: Metres the derived boundary leaves at least around the world's extent on every side.
MIN_MARGIN = 10.0
#: The derived boundary's margin as a fraction of the extent's largest side.
MARGIN_FRACTION = 0.5


@dataclass(frozen=True)
class Boundary:
    """An axis-aligned box ``min``..``max`` (metres, world frame); the faces are inside."""

    min: np.ndarray
    max: np.ndarray

    def holds(self, position: np.ndarray) -> bool:
        """Whether every row of ``position`` lies inside (False if any is not finite)."""
        if position.shape[0] == 0:
            return True
        return bool(np.all(position.min(axis=0) >= self.min)
                    and np.all(position.max(axis=0) <= self.max))

    def outside(self, position: np.ndarray) -> np.ndarray:
        """Per row: lies outside the box or is not finite."""
        return ~((position >= self.min) & (position <= self.max)).all(axis=1)

    def describe(self) -> str:
        """``x0..x1 y0..y1 z0..z1`` for messages."""
        return " ".join(f"{lo:.6g}..{hi:.6g}" for lo, hi in zip(self.min.tolist(),
                                                               self.max.tolist(), strict=True))


def world_extent(world: World, boxes: Iterable[tuple[np.ndarray, np.ndarray]] = ()
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The box around every body's position and bounding box (planes: position only), every
    mesh's triangles and the given ``(min, max)`` boxes (rooms); the origin if empty."""
    rot = quat.to_matrix(world.orientation)
    lo, hi = shape_aabbs(world.shape_type, world.shape_dims, world.position, rot)
    finite = np.isfinite(lo).all(axis=1) & np.isfinite(hi).all(axis=1)
    points = [world.position, lo[finite], hi[finite],
              *(m.triangles.reshape(-1, 3) for m in world.meshes if m is not None),
              *(np.stack((np.asarray(b_lo, float), np.asarray(b_hi, float)))
                for b_lo, b_hi in boxes)]
    every = np.concatenate([p.reshape(-1, 3) for p in points])
    if every.shape[0] == 0:
        return np.zeros(3), np.zeros(3)
    return every.min(axis=0), every.max(axis=0)


def default_boundary(world: World, boxes: Iterable[tuple[np.ndarray, np.ndarray]] = ()
                     ) -> Boundary:
    """The boundary of a world whose file gives none (see the module docstring)."""
    lo, hi = world_extent(world, boxes)
    margin = max(MIN_MARGIN, MARGIN_FRACTION * float((hi - lo).max()))
    return Boundary(lo - margin, hi + margin)

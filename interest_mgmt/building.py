"""Indoor geometry for interest management: rooms (cells), doorway portals and the BSP.

Rooms are the air inside a building (axis-aligned boxes); everything between rooms is opaque wall.
A portal is an axis-aligned rectangle in a wall, stored as its *doorway box*: the rectangle swept
across the wall gap between the two rooms, so that "air" = rooms ∪ doorway boxes exactly. Rooms
whose boxes touch share an open face, which becomes an implicit portal (conservative: no wall
is assumed where the file declares none).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dve.interest_mgmt.bsp import BspTree, build_room_bsp
from dve.interest_mgmt.errors import GeometryError

_EPS = 1e-6


@dataclass(frozen=True)
class Building:
    """Rooms ``room_lo/hi`` (r, 3); portals as doorway boxes with their axis and two rooms."""

    room_names: list[str]
    room_lo: np.ndarray
    room_hi: np.ndarray
    portal_lo: np.ndarray  # (p, 3) doorway box
    portal_hi: np.ndarray
    portal_axis: np.ndarray  # (p,) axis of the portal normal (0, 1 or 2)
    portal_rooms: np.ndarray  # (p, 2): [room on the low side, room on the high side]
    bsp: BspTree

    @property
    def n_rooms(self) -> int:
        return len(self.room_names)

    def locate(self, points: np.ndarray) -> np.ndarray:
        """Room of each point, -1 outdoors (in no room)."""
        return self.bsp.locate(points)

    def adjacency(self) -> np.ndarray:
        """(r, r) bool: rooms joined by at least one portal."""
        adj = np.zeros((self.n_rooms, self.n_rooms), bool)
        adj[self.portal_rooms[:, 0], self.portal_rooms[:, 1]] = True
        return adj | adj.T


def _axis_of(normal: np.ndarray, name: str) -> int:
    axis = int(np.argmax(np.abs(normal)))
    if abs(abs(normal[axis]) - 1.0) > 1e-6:
        raise GeometryError(f"portal {name!r}: normal {normal.tolist()} is not axis-aligned")
    return axis


def _doorway(lo: np.ndarray, hi: np.ndarray, a: int, b: int, center: np.ndarray, axis: int,
             extent: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Doorway box of a portal between rooms a and b, ordered so that a is on the low side."""
    if lo[b, axis] < lo[a, axis]:
        a, b = b, a
    face_a, face_b = hi[a, axis], lo[b, axis]
    if face_b < face_a - _EPS:
        raise GeometryError(f"portal {name!r}: rooms overlap along its normal")
    box_lo, box_hi = center - extent / 2, center + extent / 2
    box_lo[axis] = min(face_a, face_b, center[axis]) - _EPS
    box_hi[axis] = max(face_a, face_b, center[axis]) + _EPS
    return box_lo, box_hi, a, b


def _touching(lo: np.ndarray, hi: np.ndarray) -> list[tuple[int, int, int]]:
    """Room pairs whose boxes share a face of positive area: (a, b, axis) with a below b."""
    overlap = np.minimum(hi[:, None], hi[None]) - np.maximum(lo[:, None], lo[None])
    flat = np.abs(overlap) <= _EPS
    pairs = np.argwhere((flat.sum(-1) == 1) & ((overlap > _EPS).sum(-1) == 2))
    out = []
    for a, b in pairs:
        axis = int(np.argmax(flat[a, b]))
        if lo[a, axis] < lo[b, axis]:
            out.append((int(a), int(b), axis))
    return out


def build_building(names: list[str], lo: np.ndarray, hi: np.ndarray,
                   portals: list[tuple[str, str, str, np.ndarray, np.ndarray, float, float]]
                   ) -> Building:
    """Rooms (names, boxes) and portals ``(name, room_a, room_b, center, normal, width, height)``.

    Width runs along the horizontal axis in the portal plane, height along z (for a floor hole,
    with a vertical normal, width runs along x and height along y).
    """
    lo, hi = np.asarray(lo, np.float64).reshape(-1, 3), np.asarray(hi, np.float64).reshape(-1, 3)
    index = {n: i for i, n in enumerate(names)}
    bsp = build_room_bsp(lo, hi, names)
    boxes_lo, boxes_hi, axes, rooms = [], [], [], []
    for name, ra, rb, center, normal, width, height in portals:
        if ra not in index or rb not in index or ra == rb:
            raise GeometryError(f"portal {name!r}: must join two different known rooms")
        axis = _axis_of(np.asarray(normal, np.float64), name)
        in_plane = [k for k in range(3) if k != axis]
        extent = np.zeros(3)
        extent[in_plane[0]], extent[in_plane[1]] = width, height
        blo, bhi, a, b = _doorway(lo, hi, index[ra], index[rb],
                                  np.asarray(center, np.float64), axis, extent, name)
        boxes_lo.append(blo)
        boxes_hi.append(bhi)
        axes.append(axis)
        rooms.append((a, b))
    for a, b, axis in _touching(lo, hi):
        blo, bhi = np.maximum(lo[a], lo[b]), np.minimum(hi[a], hi[b])
        blo[axis] -= _EPS
        bhi[axis] += _EPS
        boxes_lo.append(blo)
        boxes_hi.append(bhi)
        axes.append(axis)
        rooms.append((a, b))
    return Building(list(names), lo, hi, np.array(boxes_lo).reshape(-1, 3),
                    np.array(boxes_hi).reshape(-1, 3), np.array(axes, np.int64),
                    np.array(rooms, np.int64).reshape(-1, 2), bsp)


def building_from_world(loaded: object) -> Building:
    """The building of a ``dve.sim.physics.worldfile.LoadedWorld`` (its ``rooms`` and
    ``portals``)."""
    rooms = loaded.rooms  # type: ignore[attr-defined]
    portals = loaded.portals  # type: ignore[attr-defined]
    return build_building(
        [r.name for r in rooms],
        np.array([r.min for r in rooms]), np.array([r.max for r in rooms]),
        [(p.name, p.rooms[0], p.rooms[1], p.center, p.normal, p.width, p.height)
         for p in portals],
    )

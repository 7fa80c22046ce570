"""Eye-to-room visibility through portal sequences, from each subscriber's actual position.

The room-to-room PVS (``pvs.py``) must hold for *every* eye in a room, so it is loose for any
one eye. Here every indoor subscriber gets its own Luebke–Georges style portal traversal in the
ground plane: from the eye, the directions through a doorway form a wedge; passing on through
the next doorway intersects the wedge with that doorway's wedge, and an empty wedge ends the
chain. A room is visible only inside the wedges that reach it, so a target entity is tested
against the wedge itself (its direction from the eye), not just its room.

Why it never misses a sightline: rooms are convex boxes and a portal lies on its room's
boundary, so a straight sightline from the eye crosses a sequence of portals, each on the
boundary of the room it is in, and never re-enters a room; its ground projection therefore
passes every portal segment (taken at the middle of the wall) of that sequence, i.e. its
direction is inside every wedge of the chain. Angles are measured from the first portal's
normal, and later portals are clipped to the half-plane in front of it (everything reachable
through the first portal lies there), so angles stay in (−90°, 90°) and never wrap. Through a
floor hole (a vertical portal) the ground-plane argument does not hold: such a chain becomes
*open* — the room behind it and every room in its conservative PVS row count as visible with no
direction test.

All subscribers advance together, one portal depth per step (a loop over depth, not over
subscribers); the wedges are kept as flat arrays sorted by (subscriber, room).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dve.interest_mgmt.building import Building
from dve.interest_mgmt.csr import expand_ranges

_ANGLE_TOL = 1e-7  # rad: grazing a door jamb still counts as seen
_FRONT_EPS = 1e-9  # m: how far in front of the first portal a clipped endpoint is put


@dataclass(frozen=True)
class RoomPortals:
    """Every portal as seen from each of its two rooms (entries grouped by room).

    For a wall portal: the mid-wall ``plane`` coordinate on ``axis`` (0 = x, 1 = y), its span
    ``lo..hi`` on the other ground axis, and ``sign`` = +1 when the other room lies towards +axis.
    Vertical portals (floor holes) have ``axis == 2``.
    """

    offsets: np.ndarray  # (r + 1,)
    other: np.ndarray
    axis: np.ndarray
    plane: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    sign: np.ndarray

    @classmethod
    def of(cls, building: Building) -> RoomPortals:
        p = len(building.portal_axis)
        axis = np.tile(building.portal_axis, 2)
        room = np.concatenate([building.portal_rooms[:, 0], building.portal_rooms[:, 1]])
        other = np.concatenate([building.portal_rooms[:, 1], building.portal_rooms[:, 0]])
        sign = np.concatenate([np.ones(p), -np.ones(p)])
        wall = np.minimum(axis, 1)
        side = 1 - wall  # the other ground axis
        k = np.tile(np.arange(p), 2)
        plane = 0.5 * (building.portal_lo[k, wall] + building.portal_hi[k, wall])
        lo, hi = building.portal_lo[k, side], building.portal_hi[k, side]
        order = np.argsort(room, kind="stable")
        offsets = np.zeros(building.n_rooms + 1, np.int64)
        np.cumsum(np.bincount(room, minlength=building.n_rooms), out=offsets[1:])
        return cls(offsets, other[order], axis[order], plane[order], lo[order], hi[order],
                   sign[order])


@dataclass(frozen=True)
class Wedges:
    """Wedges of sight sorted by ``key = row * n_rooms + room``; open ones need no test."""

    key: np.ndarray
    eye: np.ndarray  # (w, 2) ground position of the wedge's eye
    normal: np.ndarray  # (w, 2) first portal's normal: angles are measured from it
    lo: np.ndarray
    hi: np.ndarray
    open: np.ndarray
    n_rooms: int

    def sees(self, rows: np.ndarray, target_xy: np.ndarray, target_room: np.ndarray
             ) -> np.ndarray:
        """Does a wedge of subscriber ``rows[i]`` hold the direction to ``target_xy[i]``?"""
        keys = rows * self.n_rooms + target_room
        first = np.searchsorted(self.key, keys, side="left")
        count = np.searchsorted(self.key, keys, side="right") - first
        at, pair = expand_ranges(first, count)
        rel = target_xy[pair] - self.eye[at]
        n = self.normal[at]
        ahead = n[:, 0] * rel[:, 0] + n[:, 1] * rel[:, 1]
        angle = np.arctan2(n[:, 0] * rel[:, 1] - n[:, 1] * rel[:, 0], ahead)
        inside = self.open[at] | ((ahead > 0) & (angle >= self.lo[at] - _ANGLE_TOL)
                                  & (angle <= self.hi[at] + _ANGLE_TOL))
        return np.bincount(pair[inside], minlength=len(rows)) > 0

    def rooms(self) -> tuple[np.ndarray, np.ndarray]:
        """(row, room) of every room some wedge reaches (unique, sorted)."""
        keys = np.unique(self.key)
        return keys // self.n_rooms, keys % self.n_rooms


def trace_wedges(portals: RoomPortals, pvs: np.ndarray, rows: np.ndarray, eye: np.ndarray,
                 room: np.ndarray) -> Wedges:
    """Wedges of every eye (subscriber ``rows``, ground positions ``eye``, rooms ``room``)."""
    n_rooms = len(pvs)
    state_eye, cur, prev = np.arange(len(rows)), room.copy(), np.full(len(rows), -1)
    normal = np.zeros((len(rows), 2))
    lo, hi = np.full(len(rows), -np.inf), np.full(len(rows), np.inf)
    first = np.ones(len(rows), bool)
    out: list[tuple[np.ndarray, ...]] = []
    for _ in range(n_rooms):
        if len(cur) == 0:
            break
        entry, src = expand_ranges(portals.offsets[cur], np.diff(portals.offsets)[cur])
        # a straight line never goes back, nor into the eye's room again
        forward = (portals.other[entry] != prev[src]) & (
            portals.other[entry] != room[state_eye[src]])
        entry, src = entry[forward], src[forward]
        vertical = portals.axis[entry] == 2
        if vertical.any():
            holes, via = entry[vertical], src[vertical]
            out.append(_open(state_eye[via], portals.other[holes], pvs, eye))
            entry, src = entry[~vertical], src[~vertical]
        sub = state_eye[src]
        n = _entry_normal(portals, entry, normal[src], first[src])
        a, b, keep = _portal_angles(portals, entry, eye[sub], n)
        new_lo, new_hi = np.maximum(lo[src], a), np.minimum(hi[src], b)
        keep &= new_lo <= new_hi + _ANGLE_TOL
        state_eye, prev, cur = sub[keep], cur[src][keep], portals.other[entry][keep]
        normal, lo, hi = n[keep], new_lo[keep], new_hi[keep]
        first = np.zeros(len(cur), bool)
        out.append((state_eye, cur, normal, lo, hi, np.zeros(len(cur), bool)))
    return _collect(out, rows, eye, n_rooms)


def _entry_normal(portals: RoomPortals, entry: np.ndarray, inherited: np.ndarray,
                  first: np.ndarray) -> np.ndarray:
    """Angles are measured from the first portal's normal (pointing away from the eye)."""
    own = np.zeros((len(entry), 2))
    own[np.arange(len(entry)), portals.axis[entry]] = portals.sign[entry]
    return np.where(first[:, None], own, inherited)


def _portal_angles(portals: RoomPortals, entry: np.ndarray, eye: np.ndarray,
                   normal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Angular span (from ``normal``) of each portal's front part seen from ``eye``."""
    axis = portals.axis[entry]
    ends = np.zeros((2, len(entry), 2))
    rows = np.arange(len(entry))
    for k, along in enumerate((portals.lo[entry], portals.hi[entry])):
        ends[k, rows, axis] = portals.plane[entry]
        ends[k, rows, 1 - axis] = along
    rel = ends - eye[None]
    ahead = normal[None, :, 0] * rel[..., 0] + normal[None, :, 1] * rel[..., 1]
    keep = (ahead > 0).any(axis=0)
    # move an end that lies behind onto the front half-plane, along the segment
    seg = rel[1] - rel[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (_FRONT_EPS - ahead[0]) / (ahead[1] - ahead[0])
    for k in (0, 1):
        behind = ahead[k] <= 0
        fix = behind & keep
        rel[k][fix] = rel[0][fix] + t[fix, None] * seg[fix]
    ahead = normal[None, :, 0] * rel[..., 0] + normal[None, :, 1] * rel[..., 1]
    angle = np.arctan2(normal[None, :, 0] * rel[..., 1] - normal[None, :, 1] * rel[..., 0],
                       ahead)
    return np.minimum(angle[0], angle[1]), np.maximum(angle[0], angle[1]), keep


def _open(eyes: np.ndarray, rooms: np.ndarray, pvs: np.ndarray, eye: np.ndarray
          ) -> tuple[np.ndarray, ...]:
    """Open wedges: the room behind a floor hole and everything its PVS row holds."""
    pair_eye, seen = np.nonzero(pvs[rooms])
    eyes = np.concatenate([eyes, eyes[pair_eye]])
    seen = np.concatenate([rooms, seen])
    m = len(eyes)
    return eyes, seen, np.zeros((m, 2)), np.zeros(m), np.zeros(m), np.ones(m, bool)


def _collect(parts: list[tuple[np.ndarray, ...]], rows: np.ndarray, eye: np.ndarray,
             n_rooms: int) -> Wedges:
    if not parts:
        parts = [(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0),
                  np.zeros(0), np.zeros(0, bool))]
    eyes, room, normal, lo, hi, is_open = (np.concatenate(c) for c in zip(*parts, strict=True))
    key = rows[eyes] * n_rooms + room
    order = np.argsort(key, kind="stable")
    return Wedges(key[order], eye[eyes[order]], normal[order], lo[order], hi[order],
                  is_open[order], n_rooms)

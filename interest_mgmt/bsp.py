"""BSP tree over axis-aligned rooms: point location in O(depth) = O(log n) for whole arrays.

Nodes hold a general splitting plane ``n·p >= d`` (front) so any builder can fill them; the
room builder below uses axis-aligned planes through room faces, which is where the walls are.
Rooms are half-open boxes ``min <= p < max``; a point inside no room is *outside* (label -1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dve.interest_mgmt.errors import GeometryError, ShapeMismatchError

OUTSIDE = -1


def leaf_code(label: int) -> int:
    """How a child index stores a leaf labelled ``label`` (always negative)."""
    return -(label + 2)


@dataclass(frozen=True)
class BspTree:
    """Flat arrays: node ``i`` splits on ``normals[i]·p >= offsets[i]``; children < 0 are leaves."""

    normals: np.ndarray  # (n_nodes, 3)
    offsets: np.ndarray  # (n_nodes,)
    front: np.ndarray  # (n_nodes,) child index, or -(label + 2) for a leaf
    back: np.ndarray
    root: int  # node index, or a leaf code when the tree has no split at all

    @property
    def depth(self) -> int:
        """Longest root-to-leaf path (number of planes tested)."""
        if self.root < 0:
            return 0
        depth = np.zeros(len(self.front), np.int64)
        for i in range(len(self.front) - 1, -1, -1):  # children are always created after parents
            kids = [c for c in (self.front[i], self.back[i]) if c >= 0]
            depth[i] = 1 + max((depth[c] for c in kids), default=0)
        return int(depth[self.root])

    def locate(self, points: np.ndarray) -> np.ndarray:
        """Room index of every point (``OUTSIDE`` when in no room); one plane test per level."""
        points = np.asarray(points, np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ShapeMismatchError(f"points must be (n, 3), got {points.shape}")
        node = np.full(len(points), self.root, np.int64)
        live = np.flatnonzero(node >= 0)
        while len(live):
            at = node[live]
            side = np.einsum("ij,ij->i", points[live], self.normals[at]) >= self.offsets[at]
            node[live] = np.where(side, self.front[at], self.back[at])
            live = live[node[live] >= 0]
        return -node - 2


def locate_brute_force(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Reference point location: the first room whose half-open box holds the point."""
    inside = np.all((points[:, None, :] >= lo[None]) & (points[:, None, :] < hi[None]), axis=-1)
    return np.where(inside.any(axis=1), inside.argmax(axis=1), OUTSIDE)


def check_disjoint(lo: np.ndarray, hi: np.ndarray, names: list[str]) -> None:
    """Rooms must not overlap, or a point would be in two cells at once."""
    overlap = np.all(
        (np.minimum(hi[:, None], hi[None]) - np.maximum(lo[:, None], lo[None])) > 0, axis=-1
    )
    np.fill_diagonal(overlap, False)
    if overlap.any():
        i, j = np.argwhere(overlap)[0]
        raise GeometryError(f"rooms {names[i]!r} and {names[j]!r} overlap")


class _RoomBuilder:
    """Recursive split at room faces, choosing the face that best balances the two sides."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray) -> None:
        self.lo, self.hi = lo, hi
        self.normals: list[np.ndarray] = []
        self.offsets: list[float] = []
        self.front: list[int] = []
        self.back: list[int] = []

    def build(self, rlo: np.ndarray, rhi: np.ndarray, ids: np.ndarray) -> int:
        ids = ids[np.all((np.minimum(self.hi[ids], rhi) - np.maximum(self.lo[ids], rlo)) > 0, 1)]
        if len(ids) == 0:
            return leaf_code(OUTSIDE)
        if len(ids) == 1 and np.all(self.lo[ids[0]] <= rlo) and np.all(self.hi[ids[0]] >= rhi):
            return leaf_code(int(ids[0]))
        axis, split = self._choose(rlo, rhi, ids)
        node = len(self.front)
        normal = np.zeros(3)
        normal[axis] = 1.0
        self.normals.append(normal)
        self.offsets.append(split)
        self.front.append(0)
        self.back.append(0)
        blo, bhi = rlo.copy(), rhi.copy()
        bhi[axis] = split
        flo, fhi = rlo.copy(), rhi.copy()
        flo[axis] = split
        self.back[node] = self.build(blo, bhi, ids)
        self.front[node] = self.build(flo, fhi, ids)
        return node

    def _choose(self, rlo: np.ndarray, rhi: np.ndarray, ids: np.ndarray) -> tuple[int, float]:
        best: tuple[float, int, float] | None = None
        for axis in range(3):
            cand = np.unique(np.concatenate([self.lo[ids, axis], self.hi[ids, axis]]))
            cand = cand[(cand > rlo[axis]) & (cand < rhi[axis])]
            if len(cand) == 0:
                continue
            left = (self.lo[ids, axis][None] < cand[:, None]).sum(1)
            right = (self.hi[ids, axis][None] > cand[:, None]).sum(1)
            cost = np.maximum(left, right) + (left + right - len(ids))  # balance + straddlers
            k = int(np.argmin(cost))
            if best is None or cost[k] < best[0]:
                best = (float(cost[k]), axis, float(cand[k]))
        if best is None:  # unreachable for disjoint rooms: a partially covered region has a face
            raise GeometryError("cannot split region; rooms overlap")
        return best[1], best[2]


def build_room_bsp(lo: np.ndarray, hi: np.ndarray, names: list[str] | None = None) -> BspTree:
    """BSP of disjoint axis-aligned rooms ``lo[i] <= p < hi[i]`` (arrays of shape (n, 3))."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if lo.shape != hi.shape or lo.ndim != 2 or lo.shape[1] != 3:
        raise ShapeMismatchError(f"room boxes must be (n, 3), got {lo.shape} and {hi.shape}")
    check_disjoint(lo, hi, names or [str(i) for i in range(len(lo))])
    builder = _RoomBuilder(lo, hi)
    inf = np.full(3, np.inf)
    root = builder.build(-inf, inf, np.arange(len(lo)))
    n = len(builder.front)
    return BspTree(
        np.array(builder.normals, np.float64).reshape(n, 3),
        np.array(builder.offsets, np.float64),
        np.array(builder.front, np.int64),
        np.array(builder.back, np.int64),
        root,
    )

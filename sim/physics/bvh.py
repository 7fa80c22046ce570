"""Axis-aligned bounding-box tree over static primitives, built once and queried in bulk.

The tree is *implicit*: primitives are sorted along a Morton (Z-order) curve of their
centroids, cut into leaves of ``leaf_size`` consecutive primitives, and the leaves are
merged pairwise level by level into a complete binary tree. Nodes need no pointers
(children of node ``j`` on level ``l`` are ``2j`` and ``2j+1`` on level ``l+1``), so both the
build and a query for many boxes at once are whole-array operations with one loop over
tree *levels* (seed ch. 6.2.3: test children only where the parent volume overlaps).
"""

from __future__ import annotations

import numpy as np


def _morton_codes(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """30-bit Morton codes of ``points`` quantized to a 1024^3 grid spanning ``[lo, hi]``."""
    span = np.where(hi - lo > 0.0, hi - lo, 1.0)
    q = np.clip(((points - lo) / span * 1023.0).astype(np.int64), 0, 1023)
    code = np.zeros(points.shape[0], dtype=np.int64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[:, axis] >> bit) & 1) << (3 * bit + axis)
    return code


class AABBTree:
    """Bounding-volume hierarchy answering "which primitives may touch these boxes"."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, leaf_size: int = 4) -> None:
        lo = np.asarray(lo, dtype=float)
        hi = np.asarray(hi, dtype=float)
        self.leaf_size = leaf_size
        self.prim_lo = lo
        self.prim_hi = hi
        n = lo.shape[0]
        order = np.argsort(_morton_codes(0.5 * (lo + hi), lo.min(axis=0), hi.max(axis=0)),
                           kind="stable")
        n_leaves = max(1, -(-n // leaf_size))
        self.depth = int(np.ceil(np.log2(n_leaves))) if n_leaves > 1 else 0
        width = 1 << self.depth
        slots = np.full(width * leaf_size, -1, dtype=np.int64)
        slots[:n] = order
        self.leaf_prims = slots.reshape(width, leaf_size)
        valid = self.leaf_prims >= 0
        safe = np.where(valid, self.leaf_prims, 0)
        leaf_lo = np.where(valid[..., None], lo[safe], np.inf).min(axis=1)
        leaf_hi = np.where(valid[..., None], hi[safe], -np.inf).max(axis=1)
        levels = [(leaf_lo, leaf_hi)]
        while levels[-1][0].shape[0] > 1:
            clo, chi = levels[-1]
            levels.append((np.minimum(clo[0::2], clo[1::2]), np.maximum(chi[0::2], chi[1::2])))
        self.levels = levels[::-1]  # root first

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World box around everything in the tree."""
        return self.levels[0][0][0], self.levels[0][1][0]

    def query(self, qlo: np.ndarray, qhi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All ``(query_index, primitive_index)`` pairs whose boxes overlap."""
        qi = np.arange(qlo.shape[0])
        node = np.zeros_like(qi)
        for level, (nlo, nhi) in enumerate(self.levels):
            hit = np.all((qlo[qi] <= nhi[node]) & (qhi[qi] >= nlo[node]), axis=1)
            qi, node = qi[hit], node[hit]
            if level + 1 < len(self.levels):
                qi = np.repeat(qi, 2)
                node = (np.repeat(node, 2) << 1) | np.tile([0, 1], node.shape[0])
        qi = np.repeat(qi, self.leaf_size)
        prim = self.leaf_prims[node].reshape(-1)
        keep = prim >= 0
        qi, prim = qi[keep], prim[keep]
        hit = np.all((qlo[qi] <= self.prim_hi[prim]) & (qhi[qi] >= self.prim_lo[prim]), axis=1)
        return qi[hit], prim[hit]

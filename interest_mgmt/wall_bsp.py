"""BSP from wall segments on the ground plane (vertical walls of any orientation).

The classic autopartition: every node splits on the line through one wall (``n·p >= d`` is the
front); walls that cross that line are cut in two and go to both sides, walls on the line are
used up. When no wall is left the region is a convex *cell* that no wall crosses, so two points
in the same cell see each other as far as the walls go — what the room BSP gives for boxes, here
for arbitrary floor plans. Each node picks, among a few candidate walls, the one that cuts the
fewest other walls and balances the two sides best (the usual heuristic; cuts grow the tree).
The result is a :class:`~dve.interest_mgmt.bsp.BspTree`, so point location is the same
whole-array descent (one plane test per level); leaves are labelled with cell ids 0..c-1.
"""

from __future__ import annotations

import numpy as np

from dve.interest_mgmt.bsp import BspTree, leaf_code
from dve.interest_mgmt.errors import GeometryError, ShapeMismatchError

_TOL = 1e-9


class _WallBuilder:
    def __init__(self, candidates: int) -> None:
        self.candidates = candidates
        self.normals: list[tuple[float, float, float]] = []
        self.offsets: list[float] = []
        self.front: list[int] = []
        self.back: list[int] = []
        self.n_cells = 0

    def build(self, walls: np.ndarray) -> int:
        if len(walls) == 0:
            self.n_cells += 1
            return leaf_code(self.n_cells - 1)
        normal, offset = self._choose(walls)
        side = walls @ normal - offset  # (m, 2): signed distance of both ends
        front, back = self._split(walls, side)
        node = len(self.front)
        self.normals.append((float(normal[0]), float(normal[1]), 0.0))
        self.offsets.append(offset)
        self.front.append(0)
        self.back.append(0)
        self.back[node] = self.build(back)
        self.front[node] = self.build(front)
        return node

    def _choose(self, walls: np.ndarray) -> tuple[np.ndarray, float]:
        pick = walls[np.linspace(0, len(walls) - 1, min(self.candidates, len(walls))).astype(int)]
        lines = [_line(a, b) for a, b in pick]
        costs = []
        for normal, offset in lines:
            side = walls @ normal - offset
            ahead = (side > _TOL).any(axis=1)
            behind = (side < -_TOL).any(axis=1)
            costs.append(3.0 * (ahead & behind).sum() + abs(int(ahead.sum()) - int(behind.sum())))
        return lines[int(np.argmin(costs))]

    @staticmethod
    def _split(walls: np.ndarray, side: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ahead = (side > _TOL).any(axis=1)
        behind = (side < -_TOL).any(axis=1)
        cut = ahead & behind
        t = side[cut, 0] / (side[cut, 0] - side[cut, 1])
        mid = walls[cut, 0] + t[:, None] * (walls[cut, 1] - walls[cut, 0])
        first_ahead = side[cut, 0] > 0
        near, far = walls[cut, 0], walls[cut, 1]
        piece_a = np.stack([near, mid], axis=1)
        piece_b = np.stack([mid, far], axis=1)
        front = np.concatenate([walls[ahead & ~behind], piece_a[first_ahead],
                                piece_b[~first_ahead]])
        back = np.concatenate([walls[behind & ~ahead], piece_b[first_ahead],
                               piece_a[~first_ahead]])
        return front, back


def _line(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    direction = b - a
    normal = np.array([-direction[1], direction[0]]) / np.hypot(*direction)
    return normal, float(normal @ a)


def build_wall_bsp(walls: np.ndarray, candidates: int = 8) -> tuple[BspTree, int]:
    """BSP of wall segments ``walls`` (m, 2, 2): [[x0, y0], [x1, y1]] each; (tree, n_cells)."""
    walls = np.asarray(walls, np.float64)
    if walls.ndim != 3 or walls.shape[1:] != (2, 2):
        raise ShapeMismatchError(f"walls must be (m, 2, 2), got {walls.shape}")
    if len(walls) and (np.hypot(*(walls[:, 1] - walls[:, 0]).T) <= _TOL).any():
        raise GeometryError("a wall segment has zero length")
    builder = _WallBuilder(candidates)
    root = builder.build(walls)
    n = len(builder.front)
    tree = BspTree(np.array(builder.normals, np.float64).reshape(n, 3),
                   np.array(builder.offsets, np.float64), np.array(builder.front, np.int64),
                   np.array(builder.back, np.int64), root)
    return tree, builder.n_cells

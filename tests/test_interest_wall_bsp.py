"""BSP from wall segments: no wall crosses a cell; location agrees with the splitting lines."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.interest_mgmt.errors import GeometryError, ShapeMismatchError
from dve.interest_mgmt.wall_bsp import build_wall_bsp


def _crosses(p: np.ndarray, q: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Brute force: does segment p→q (k, 2) properly cross any wall (m, 2, 2)?"""
    a, b = walls[None, :, 0], walls[None, :, 1]
    p, q = p[:, None], q[:, None]

    def orient(u: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
        return np.sign((v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1])
                       - (v[..., 1] - u[..., 1]) * (w[..., 0] - u[..., 0]))

    return ((orient(p, q, a) * orient(p, q, b) < 0)
            & (orient(a, b, p) * orient(a, b, q) < 0)).any(axis=1)


def _locate(tree, xy: np.ndarray) -> np.ndarray:
    return tree.locate(np.column_stack([xy, np.zeros(len(xy))]))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31), st.integers(1, 25))
def test_no_wall_crosses_a_cell(seed: int, n_walls: int) -> None:
    rng = np.random.default_rng(seed)
    start = rng.uniform(0, 50, (n_walls, 2))
    angle = rng.uniform(0, np.pi, n_walls)
    length = rng.uniform(2, 25, n_walls)
    walls = np.stack([start, start + length[:, None] * np.column_stack(
        [np.cos(angle), np.sin(angle)])], axis=1)
    tree, n_cells = build_wall_bsp(walls)
    p, q = rng.uniform(-10, 60, (3000, 2)), rng.uniform(-10, 60, (3000, 2))
    cell_p, cell_q = _locate(tree, p), _locate(tree, q)
    assert cell_p.min() >= 0 and cell_p.max() < n_cells
    same = cell_p == cell_q
    assert not _crosses(p[same], q[same], walls).any()
    # and the cells are not one big cell: pairs across a wall land in different cells
    crossing = _crosses(p, q, walls)
    assert (cell_p[crossing] != cell_q[crossing]).all()


def test_office_floor_plan_cells() -> None:
    # a 20 × 10 box split by an interior wall with a door gap at y in [4, 6]
    walls = np.array([
        [[0, 0], [20, 0]], [[20, 0], [20, 10]], [[20, 10], [0, 10]], [[0, 10], [0, 0]],
        [[10, 0], [10, 4]], [[10, 6], [10, 10]],
    ], float)
    tree, n_cells = build_wall_bsp(walls)
    left, right = _locate(tree, np.array([[5.0, 2.0], [15.0, 2.0]]))
    assert left != right and n_cells >= 3  # inside left, inside right, outside (and cuts)
    assert tree.depth <= 2 * len(walls)


def test_bad_walls_are_rejected() -> None:
    with pytest.raises(ShapeMismatchError):
        build_wall_bsp(np.zeros((3, 2)))
    with pytest.raises(GeometryError):
        build_wall_bsp(np.array([[[1.0, 1.0], [1.0, 1.0]]]))

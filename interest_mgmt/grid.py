"""Uniform cell grid on the ground plane (x, y) or in 3D, and cell neighbourhoods.

A region of radius ``R`` cells around a continuous position ``u`` (in cell units) holds, per
axis, the cells ``floor(u - R) .. floor(u + R)``. For an integer radius ``r`` this is exactly the
``(2r + 1)^d`` block around the subscriber's own cell — radius 2 is the seed's 5×5 neighbourhood
— and it always covers every point within ``r`` cell sizes of the subscriber (L∞).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from dve.interest_mgmt.errors import GridConfigError, ShapeMismatchError

_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


@lru_cache(maxsize=16)
def _block(width: int, dims: int) -> np.ndarray:
    """Offsets of a ``width``^dims block of cells, (width^dims, dims); cached (read-only)."""
    block = np.stack(np.meshgrid(*[np.arange(width)] * dims, indexing="ij"), axis=-1)
    block = block.reshape(-1, dims)
    block.flags.writeable = False
    return block


@dataclass(frozen=True)
class GridSpec:
    """Cell size (m), dimension (2 = ground plane x, y; 3 = x, y, z) and origin."""

    cell_size: float
    dims: int = 2
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not self.cell_size > 0:
            raise GridConfigError(f"cell_size must be positive, got {self.cell_size}")
        if self.dims not in (2, 3):
            raise GridConfigError(f"dims must be 2 or 3, got {self.dims}")

    def to_cell_units(self, positions: np.ndarray) -> np.ndarray:
        positions = np.asarray(positions, np.float64)
        if positions.ndim != 2 or positions.shape[1] < self.dims:
            raise ShapeMismatchError(
                f"positions must be (n, >= {self.dims}), got {positions.shape}")
        origin = np.asarray(self.origin[: self.dims])
        return (positions[:, : self.dims] - origin) / self.cell_size

    def cells_of(self, positions: np.ndarray) -> np.ndarray:
        """Integer cell coordinates ``(n, dims)`` of positions."""
        return np.floor(self.to_cell_units(positions)).astype(np.int64)

    def keys(self, cells: np.ndarray) -> np.ndarray:
        """Pack cell coordinates (..., dims) into one sortable int64 per cell."""
        shifted = np.asarray(cells, np.int64) + _KEY_OFFSET
        if shifted.size and (shifted.min() < 0 or shifted.max() >= 1 << _KEY_BITS):
            raise GridConfigError(f"cell coordinates exceed ±{_KEY_OFFSET}; use larger cells")
        key = np.zeros(shifted.shape[:-1], np.int64)
        for axis in range(shifted.shape[-1]):
            key = (key << _KEY_BITS) | shifted[..., axis]
        return key

    def cells_of_keys(self, keys: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`keys` for keys of this grid's dimension."""
        keys = np.asarray(keys, np.int64)
        mask = (1 << _KEY_BITS) - 1
        return np.stack([((keys >> (_KEY_BITS * (self.dims - 1 - axis))) & mask) - _KEY_OFFSET
                         for axis in range(self.dims)], axis=-1)

    def region(self, units: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Cells within ``radius`` cells of each position: ``(m, w**dims, dims)`` coords + mask.

        ``w`` is the widest a region of that radius can be; entries past a position's own width
        are masked out, so the whole batch stays one rectangular array.
        """
        if radius < 0:
            raise GridConfigError(f"radius must not be negative, got {radius}")
        lo = np.floor(units - radius).astype(np.int64)
        hi = np.floor(units + radius).astype(np.int64)
        cells = lo[:, None, :] + _block(int(np.floor(2 * radius)) + 2, self.dims)[None]
        valid = np.all(cells <= hi[:, None, :], axis=-1)
        return cells, valid

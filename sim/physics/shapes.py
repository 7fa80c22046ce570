"""Collision shapes as plain records: a type code plus three dimension numbers.

The world stores shapes in two arrays (``shape_type`` and ``shape_dims``) so the narrow
phase can select all bodies of one type with a mask. Meaning of ``dims`` per type:

* sphere  -- ``(radius, 0, 0)``
* capsule -- ``(radius, half_length, 0)``; the segment runs along the local z axis
* box     -- ``(hx, hy, hz)`` half extents along the local axes
* plane   -- unused; the plane passes through the body position with local +z as normal
* mesh    -- unused; ``mesh`` indexes the world's mesh instances
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from dve.sim.errors import ShapeError


class ShapeType(IntEnum):
    """Shape codes; the order defines which body is "a" in a pair (lower code first)."""

    SPHERE = 0
    CAPSULE = 1
    BOX = 2
    PLANE = 3
    MESH = 4


#: The codes as plain ints, for comparisons with a ``shape_type`` array in per-step code:
#: numpy compares an array with an IntEnum member several times slower than with an int.
SPHERE, CAPSULE, BOX, PLANE, MESH = (int(t) for t in ShapeType)


#: Shapes that cannot move (no finite volume or no inertia model).
STATIC_ONLY = frozenset({ShapeType.PLANE, ShapeType.MESH})


@dataclass(frozen=True)
class Shape:
    """One shape description, as passed to :meth:`World.add_body`."""

    type: ShapeType
    dims: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mesh: object | None = field(default=None, compare=False)


def _positive(name: str, *values: float) -> None:
    for v in values:
        if not (np.isfinite(v) and v > 0.0):
            raise ShapeError(f"{name} must be a positive finite number, got {v!r}")


def sphere(radius: float) -> Shape:
    """A sphere of ``radius`` metres."""
    _positive("sphere radius", radius)
    return Shape(ShapeType.SPHERE, (float(radius), 0.0, 0.0))


def capsule(radius: float, half_length: float) -> Shape:
    """A capsule: segment of ``2*half_length`` along local z, swept by ``radius``."""
    _positive("capsule radius", radius)
    if not (np.isfinite(half_length) and half_length >= 0.0):
        raise ShapeError(f"capsule half_length must be >= 0, got {half_length!r}")
    return Shape(ShapeType.CAPSULE, (float(radius), float(half_length), 0.0))


def box(half_extents: tuple[float, float, float] | np.ndarray) -> Shape:
    """An oriented box with the given half extents."""
    he = tuple(float(v) for v in np.asarray(half_extents, dtype=float).reshape(3))
    _positive("box half extent", *he)
    return Shape(ShapeType.BOX, he)  # type: ignore[arg-type]


def plane() -> Shape:
    """An infinite plane through the body position, normal along the body's local +z."""
    return Shape(ShapeType.PLANE)


def mesh(triangle_mesh: object) -> Shape:
    """A static triangle mesh (a :class:`dve.sim.physics.mesh.TriangleMesh`)."""
    return Shape(ShapeType.MESH, mesh=triangle_mesh)


def bounding_radius(shape_type: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """Radius of a sphere around the body origin that encloses each finite shape."""
    # nested ``where``s rather than ``np.select``: the same choice (the codes exclude each
    # other) at a fraction of select's fixed cost, which dominates on a step's few bodies
    return np.where(shape_type == SPHERE, dims[:, 0],
                    np.where(shape_type == CAPSULE, dims[:, 0] + dims[:, 1],
                             np.where(shape_type == BOX, np.linalg.norm(dims, axis=1), np.inf)))

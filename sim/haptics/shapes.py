"""Distance fields the haptic renderer can touch: analytic primitives and voxel grids.

Primitives need no grid: their exact signed distance is cheaper than a trilinear lookup.
Every field lives in its body's frame (the renderer transforms the tool in) and offers a
batch ``sample`` for analysis and tests and a plain-float ``sample_one`` for the 1 kHz loop,
where numpy's per-call overhead would dominate a single point.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from dve.sim.errors import ShapeError
from dve.sim.haptics.sdf import build_signed_distance_grid
from dve.sim.physics.geometry import box_signed_distance, safe_normalize
from dve.sim.physics.mesh import TriangleMesh
from dve.sim.physics.shapes import Shape, ShapeType

_UP = np.array([0.0, 0.0, 1.0])


class DistanceField(Protocol):
    """Signed distance (negative inside) and its gradient in the body frame."""

    #: Radius around the body origin enclosing the surface (``inf`` for unbounded fields).
    bounding_radius: float

    def sample(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def potential_one(self, x: float, y: float, z: float) -> float: ...

    def sample_one(self, x: float, y: float, z: float) -> tuple[float, float, float, float]: ...


class SphereField:
    """Sphere of ``radius`` around the body origin."""

    def __init__(self, radius: float) -> None:
        if not (math.isfinite(radius) and radius > 0.0):
            raise ShapeError(f"sphere radius must be positive, got {radius!r}")
        self.radius = float(radius)
        self.bounding_radius = self.radius

    def sample(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        unit, length = safe_normalize(p, _UP)
        return length - self.radius, unit

    def potential_one(self, x: float, y: float, z: float) -> float:
        return math.sqrt(x * x + y * y + z * z) - self.radius

    def sample_one(self, x: float, y: float, z: float) -> tuple[float, float, float, float]:
        d = math.sqrt(x * x + y * y + z * z)
        if d < 1e-12:
            return -self.radius, 0.0, 0.0, 1.0
        return d - self.radius, x / d, y / d, z / d


class BoxField:
    """Box with ``half_extents`` centred on the body origin, axes along the body axes."""

    def __init__(self, half_extents: tuple[float, float, float] | np.ndarray) -> None:
        he = np.asarray(half_extents, dtype=float).reshape(3)
        if not np.all(np.isfinite(he) & (he > 0.0)):
            raise ShapeError(f"box half extents must be positive, got {he.tolist()}")
        self.half = he
        self._half = tuple(he.tolist())
        self.bounding_radius = float(np.linalg.norm(he))

    def sample(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        phi = box_signed_distance(p, self.half)
        q = np.abs(p) - self.half
        sign = np.where(p < 0.0, -1.0, 1.0)
        outward, _ = safe_normalize(np.maximum(q, 0.0) * sign, _UP)
        face = np.eye(3)[np.argmax(q, axis=1)] * sign
        return phi, np.where((phi > 0.0)[:, None], outward, face)

    def potential_one(self, x: float, y: float, z: float) -> float:
        return self.sample_one(x, y, z)[0]

    def sample_one(self, x: float, y: float, z: float) -> tuple[float, float, float, float]:
        hx, hy, hz = self._half
        qx, qy, qz = abs(x) - hx, abs(y) - hy, abs(z) - hz
        sx = -1.0 if x < 0.0 else 1.0
        sy = -1.0 if y < 0.0 else 1.0
        sz = -1.0 if z < 0.0 else 1.0
        if qx > 0.0 or qy > 0.0 or qz > 0.0:
            ox, oy, oz = max(qx, 0.0), max(qy, 0.0), max(qz, 0.0)
            d = math.sqrt(ox * ox + oy * oy + oz * oz)
            return d, sx * ox / d, sy * oy / d, sz * oz / d
        if qx >= qy and qx >= qz:
            return qx, sx, 0.0, 0.0
        if qy >= qz:
            return qy, 0.0, sy, 0.0
        return qz, 0.0, 0.0, sz


class PlaneField:
    """Half-space below the body's local z = 0 plane (solid side is local -z), as in sim."""

    bounding_radius = math.inf

    def sample(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        return p[:, 2].copy(), np.broadcast_to(_UP, p.shape).copy()

    def potential_one(self, x: float, y: float, z: float) -> float:
        return z

    def sample_one(self, x: float, y: float, z: float) -> tuple[float, float, float, float]:
        return z, 0.0, 0.0, 1.0


def field_for_shape(shape: Shape, grid_spacing: float | None = None) -> DistanceField:
    """The haptic field of a sim shape; meshes are voxelized at ``grid_spacing`` metres."""
    if shape.type == ShapeType.SPHERE:
        return SphereField(shape.dims[0])
    if shape.type == ShapeType.BOX:
        return BoxField(shape.dims)
    if shape.type == ShapeType.PLANE:
        return PlaneField()
    if shape.type == ShapeType.MESH:
        if grid_spacing is None:
            raise ShapeError("a mesh shape needs grid_spacing to build its distance grid")
        if not isinstance(shape.mesh, TriangleMesh):
            raise ShapeError("mesh shape carries no TriangleMesh")
        return build_signed_distance_grid(shape.mesh, grid_spacing)
    raise ShapeError(f"no haptic distance field for shape type {ShapeType(shape.type).name}")


"""Vectorized unit-quaternion helpers.

Quaternions are stored scalar-last, ``(x, y, z, w)``, like PyBullet and SciPy, one per row.
All functions take and return whole arrays so the hot path never loops per body.
"""

from __future__ import annotations

import numpy as np

from dve.sim.physics.geometry import cross, norm

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def normalize(q: np.ndarray) -> np.ndarray:
    """Return ``q`` scaled to unit length along the last axis."""
    return q / norm(q)[..., None]


def multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``)."""
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        (
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ),
        axis=-1,
    )


def conjugate(q: np.ndarray) -> np.ndarray:
    """Inverse of a unit quaternion."""
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` whose columns are the body axes in world frame."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.empty((*q.shape[:-1], 3, 3))
    m[..., 0, 0] = 1.0 - 2.0 * (yy + zz)
    m[..., 0, 1] = 2.0 * (xy - wz)
    m[..., 0, 2] = 2.0 * (xz + wy)
    m[..., 1, 0] = 2.0 * (xy + wz)
    m[..., 1, 1] = 1.0 - 2.0 * (xx + zz)
    m[..., 1, 2] = 2.0 * (yz - wx)
    m[..., 2, 0] = 2.0 * (xz - wy)
    m[..., 2, 1] = 2.0 * (yz + wx)
    m[..., 2, 2] = 1.0 - 2.0 * (xx + yy)
    return m


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` by unit quaternions ``q`` (broadcasting over leading axes)."""
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * cross(u, v)
    return v + w * t + cross(u, t)


def from_axis_angle(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Quaternions for rotations of ``angle`` radians about (not necessarily unit) ``axis``."""
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    half = 0.5 * np.asarray(angle, dtype=float)[..., None]
    return np.concatenate((axis * np.sin(half), np.cos(half)), axis=-1)


def integrate(q: np.ndarray, omega: np.ndarray, dt: float) -> np.ndarray:
    """Advance orientations by world-frame angular velocity ``omega`` over ``dt``.

    Uses the exact rotation of the constant angular velocity (exponential map), which stays
    accurate for fast spins where the first-order ``q + dt/2 * w*q`` update drifts.
    """
    return normalize(multiply(from_rotation_vector(np.asarray(omega, dtype=float) * dt), q))


def from_rotation_vector(r: np.ndarray) -> np.ndarray:
    """Quaternions rotating by ``|r|`` radians about ``r``; the zero vector gives the identity."""
    r = np.asarray(r, dtype=float)
    angle = norm(r)
    half = 0.5 * angle
    # sin(half)/angle, whose limit at 0 is 1/2 (np.sinc does the same at twice the cost)
    scale = np.divide(np.sin(half), angle, out=np.full_like(angle, 0.5), where=angle > 0.0)
    out = np.empty((*r.shape[:-1], 4))
    np.multiply(r, scale[..., None], out=out[..., :3])
    np.cos(half, out=out[..., 3])
    return out

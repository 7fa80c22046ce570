"""Orientation conversions between DIS Euler angles, quaternions and rotation matrices.

DIS (IEEE 1278.1) sends orientation as Euler angles ``(psi, theta, phi)``: yaw about Z,
then pitch about the new Y, then roll about the new X, taking world axes to body axes.
The simulation core keeps scalar-last unit quaternions ``(x, y, z, w)`` that rotate body
vectors into the world (see :mod:`dve.sim.quat`); these helpers translate between the two
and add the few quaternion operations dead reckoning needs on top of ``quat``.
All functions work on whole arrays (one orientation per row).
"""

from __future__ import annotations

import numpy as np

from dve.sim import quat
from dve.sim.physics.geometry import norm


def euler_to_quat(euler: np.ndarray) -> np.ndarray:
    """Body-to-world quaternions for DIS Euler angles ``(..., 3)`` (psi, theta, phi)."""
    half = 0.5 * np.asarray(euler, dtype=float)
    cps, cth, cph = np.cos(half[..., 0]), np.cos(half[..., 1]), np.cos(half[..., 2])
    sps, sth, sph = np.sin(half[..., 0]), np.sin(half[..., 1]), np.sin(half[..., 2])
    return np.stack(
        (
            cps * cth * sph - sps * sth * cph,
            cps * sth * cph + sps * cth * sph,
            sps * cth * cph - cps * sth * sph,
            cps * cth * cph + sps * sth * sph,
        ),
        axis=-1,
    )


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """DIS Euler angles (psi, theta, phi) of body-to-world quaternions; theta in [-pi/2, pi/2]."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m00 = 1.0 - 2.0 * (y * y + z * z)
    m10 = 2.0 * (x * y + w * z)
    m20 = 2.0 * (x * z - w * y)
    m21 = 2.0 * (y * z + w * x)
    m22 = 1.0 - 2.0 * (x * x + y * y)
    # atan2 instead of asin keeps theta accurate near +-90 degrees.
    theta = np.arctan2(-m20, np.hypot(m00, m10))
    return np.stack((np.arctan2(m10, m00), theta, np.arctan2(m21, m22)), axis=-1)


def world_to_body_matrix(euler: np.ndarray) -> np.ndarray:
    """The DIS matrix ``[R]w->b`` of IEEE 1278.1 Annex E, built from the Euler angles."""
    euler = np.asarray(euler, dtype=float)
    cps, cth, cph = np.cos(euler[..., 0]), np.cos(euler[..., 1]), np.cos(euler[..., 2])
    sps, sth, sph = np.sin(euler[..., 0]), np.sin(euler[..., 1]), np.sin(euler[..., 2])
    m = np.empty((*euler.shape[:-1], 3, 3))
    m[..., 0, 0] = cth * cps
    m[..., 0, 1] = cth * sps
    m[..., 0, 2] = -sth
    m[..., 1, 0] = sph * sth * cps - cph * sps
    m[..., 1, 1] = sph * sth * sps + cph * cps
    m[..., 1, 2] = sph * cth
    m[..., 2, 0] = cph * sth * cps + sph * sps
    m[..., 2, 1] = cph * sth * sps - sph * cps
    m[..., 2, 2] = cph * cth
    return m


def matrix_to_euler(world_to_body: np.ndarray) -> np.ndarray:
    """DIS Euler angles from a ``[R]w->b`` matrix (the inverse of :func:`world_to_body_matrix`)."""
    m = world_to_body
    theta = np.arctan2(-m[..., 0, 2], np.hypot(m[..., 0, 0], m[..., 0, 1]))
    return np.stack(
        (np.arctan2(m[..., 0, 1], m[..., 0, 0]), theta, np.arctan2(m[..., 1, 2], m[..., 2, 2])),
        axis=-1,
    )


def half_angle_cos(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``cos`` of half the rotation angle between unit quaternions ``a`` and ``b`` (``|a·b|``,
    the scalar part of ``conj(a) b``): one dot product, for comparing angles against limits
    without :func:`angle_between`'s product and arctangent."""
    return np.abs(np.einsum("...i,...i->...", a, b))


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation angle (radians, in [0, pi]) taking orientation ``a`` to ``b``."""
    d = quat.multiply(quat.conjugate(a), b)
    return 2.0 * np.arctan2(norm(d[..., :3]), np.abs(d[..., 3]))


def slerp(a: np.ndarray, b: np.ndarray, weight: np.ndarray | float) -> np.ndarray:
    """Spherical interpolation from ``a`` (weight 0) to ``b`` (weight 1) along the short arc."""
    weight = np.asarray(weight, dtype=float)[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0.0, -b, b)
    dot = np.abs(dot)
    omega = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_omega = np.sin(omega)
    near = sin_omega < 1e-9
    safe = np.where(near, 1.0, sin_omega)
    wa = np.where(near, 1.0 - weight, np.sin((1.0 - weight) * omega) / safe)
    wb = np.where(near, weight, np.sin(weight * omega) / safe)
    return quat.normalize(wa * a + wb * b)

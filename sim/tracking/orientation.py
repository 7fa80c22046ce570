"""Extended Kalman filter for tracked orientations (seed §2.5) with joint-limit
pseudo-measurements (seed §2.6), batched over ``S`` sensors or joints.

State per sensor ``[qx, qy, qz, qw, wx, wy, wz]``: the project's scalar-last unit quaternion and
the angular velocity (world frame, or parent frame for a joint). The prediction rotates ``q`` by
the exact rotation of constant ``w`` over ``dt`` (2.8); the Jacobian of that map replaces ``A``
in (2.9). The quaternion is measured directly (``H = [I4 0]``) and renormalized after each
correction, with the covariance projected by the normalization's Jacobian so it stays tangent
to the unit sphere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dve.sim import quat
from dve.sim.tracking.common import (
    TrackingError,
    check_forgetting,
    check_interval,
    residual_noise_estimate,
)

STATE = 7
_SMALL = 1e-9


def left_matrix(a: np.ndarray) -> np.ndarray:
    """``(S, 4, 4)`` matrices ``L(a)`` with ``L(a) @ b == quat.multiply(a, b)``."""
    x, y, z, w = (a[:, i] for i in range(4))
    return np.stack(
        (
            np.stack((w, -z, y, x), axis=-1),
            np.stack((z, w, -x, y), axis=-1),
            np.stack((-y, x, w, z), axis=-1),
            np.stack((-x, -y, -z, w), axis=-1),
        ),
        axis=1,
    )


def right_matrix(b: np.ndarray) -> np.ndarray:
    """``(S, 4, 4)`` matrices ``R(b)`` with ``R(b) @ a == quat.multiply(a, b)``."""
    x, y, z, w = (b[:, i] for i in range(4))
    return np.stack(
        (
            np.stack((w, z, -y, x), axis=-1),
            np.stack((-z, w, x, y), axis=-1),
            np.stack((y, -x, w, z), axis=-1),
            np.stack((-x, -y, -z, w), axis=-1),
        ),
        axis=1,
    )


def rotation_vector(q: np.ndarray) -> np.ndarray:
    """Axis times angle (radians, shortest way) of unit quaternions ``(S, 4)``."""
    q = np.where(q[:, 3:4] < 0.0, -q, q)
    s = np.linalg.norm(q[:, :3], axis=1)
    angle = 2.0 * np.arctan2(s, q[:, 3])
    scale = np.where(s > _SMALL, angle / np.where(s > _SMALL, s, 1.0), 2.0)
    return q[:, :3] * scale[:, None]


def spin_jacobian(q: np.ndarray, omega: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Predicted quaternions ``exp(omega dt) * q`` and the ``(S, 7, 7)`` Jacobian of the step.

    With ``d = [s * omega, cos h]``, ``h = |omega| dt / 2`` and ``s = sin(h) / |omega|``:
    ``d(d*q)/dq = L(d)`` and ``d(d*q)/domega = R(q) dd/domega``; the small-speed limits
    (``s -> dt/2``, second-order coefficient ``-> -dt^3/24``) keep it finite at rest.
    """
    speed = np.linalg.norm(omega, axis=1)
    moving = speed > _SMALL
    safe = np.where(moving, speed, 1.0)
    half = 0.5 * speed * dt
    s = np.where(moving, np.sin(half) / safe, 0.5 * dt)
    c2 = np.where(moving, (0.5 * dt * np.cos(half) - s) / (safe * safe), -(dt**3) / 24.0)
    d = np.concatenate((omega * s[:, None], np.cos(half)[:, None]), axis=1)
    dd = np.empty((q.shape[0], 4, 3))
    dd[:, :3, :] = (
        s[:, None, None] * np.eye(3) + c2[:, None, None] * omega[:, :, None] * omega[:, None, :]
    )
    dd[:, 3, :] = -0.5 * dt * s[:, None] * omega
    jac = np.zeros((q.shape[0], STATE, STATE))
    jac[:, :4, :4] = left_matrix(d)
    jac[:, :4, 4:] = right_matrix(q) @ dd
    jac[:, 4:, 4:] = np.eye(3)
    return quat.multiply(d, q), jac


@dataclass(frozen=True)
class JointLimits:
    """Per-joint constraints as the seed's error terms (§2.6), in ``e = 2 vec(q)`` coordinates.

    ``e = 2 sin(angle/2) axis`` is the Euler-parameter vector of the joint rotation (``~ angle *
    axis`` for small angles) and makes every error term linear in the state. ``locked_axes``
    ``(S, 2, 3)`` are the unit vectors ``v`` the joint cannot turn about (both rows for a 1-DOF
    hinge, one for 2 DOF, zero rows when unused): pseudo-measurements ``e . v = 0`` and
    ``w . v = 0``. ``limit_axis`` ``(S, 3)`` and ``limit_angles`` ``(S, 2)`` (radians, ``-inf/inf``
    for none) bound the rotation about a free axis: ``E = max(0, t1 - e.n, e.n - t2)`` is measured
    as zero only while violated.
    """

    locked_axes: np.ndarray
    limit_axis: np.ndarray
    limit_angles: np.ndarray
    pseudo_noise: float = 1e-6

    def rows(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Measurement rows ``(S, 5, 7)`` and innovations ``(S, 5)`` for states with ``qw >= 0``."""
        e = 2.0 * state[:, :3]
        h = np.zeros((state.shape[0], 5, STATE))
        h[:, 0:2, 0:3] = 2.0 * self.locked_axes
        h[:, 2:4, 4:7] = self.locked_axes
        innovation = np.zeros((state.shape[0], 5))
        innovation[:, 0:2] = -np.einsum("sij,sj->si", self.locked_axes, e)
        innovation[:, 2:4] = -np.einsum("sij,sj->si", self.locked_axes, state[:, 4:])
        along = np.einsum("sj,sj->s", self.limit_axis, e)
        lo, hi = (
            2.0 * np.sin(0.5 * np.clip(self.limit_angles[:, k], -np.pi, np.pi)) for k in (0, 1)
        )
        target = np.clip(along, lo, hi)
        violated = target != along
        h[:, 4, 0:3] = np.where(violated[:, None], 2.0 * self.limit_axis, 0.0)
        innovation[:, 4] = target - along
        return h, innovation


def _kalman_correction(
    x: np.ndarray, p: np.ndarray, h: np.ndarray, innovation: np.ndarray, r: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Batched (2.5)-(2.7) for rows ``h`` ``(S, m, 7)`` and per-sensor variances ``r`` ``(S,)``."""
    ph = p @ h.transpose(0, 2, 1)
    s = h @ ph + r[:, None, None] * np.eye(h.shape[1])
    gain = np.linalg.solve(s, ph.transpose(0, 2, 1)).transpose(0, 2, 1)
    x = x + np.einsum("smk,sk->sm", gain, innovation)
    p = p - gain @ h @ p
    return x, 0.5 * (p + p.transpose(0, 2, 1))


def _renormalize(x: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit quaternions, and the covariance mapped through ``d(q/|q|)/dq = (I - u u^T)/|q|``."""
    norm = np.linalg.norm(x[:, :4], axis=1)
    u = x[:, :4] / norm[:, None]
    jac = np.broadcast_to(np.eye(STATE), p.shape).copy()
    jac[:, :4, :4] = (np.eye(4) - u[:, :, None] * u[:, None, :]) / norm[:, None, None]
    x = x.copy()
    x[:, :4] = u
    return x, jac @ p @ jac.transpose(0, 2, 1)


class OrientationEKF:
    """Quaternion + angular-velocity EKF over ``S`` sensors.

    ``angular_noise``: spectral density of the white angular acceleration (rad²/s³);
    ``measurement_noise``: variance of each measured quaternion component (scalar or ``(S,)``).
    ``velocity_correction`` is the seed's §2.5.4 step (angular velocity from the filtered
    rotation between updates); ``noise_forgetting`` enables the adaptive measurement noise.
    """

    def __init__(
        self,
        orientation: np.ndarray,
        *,
        angular_noise: float = 10.0,
        measurement_noise: float | np.ndarray = 1e-4,
        initial_rate_variance: float = 10.0,
        velocity_correction: bool = False,
        noise_forgetting: float | None = None,
        noise_floor: float = 1e-12,
    ) -> None:
        orientation = np.asarray(orientation, dtype=float)
        if orientation.ndim != 2 or orientation.shape[1] != 4:
            raise TrackingError(f"orientations must have shape (S, 4), got {orientation.shape}")
        if angular_noise <= 0.0 or initial_rate_variance <= 0.0:
            raise TrackingError("angular and initial rate noise must be positive")
        check_forgetting(noise_forgetting)
        self.sensors = orientation.shape[0]
        r = np.broadcast_to(np.asarray(measurement_noise, dtype=float), (self.sensors,))
        if not np.all(r > 0.0):
            raise TrackingError("measurement noise must be positive")
        self._r = r.copy()
        self.angular_noise = angular_noise
        self.state = np.zeros((self.sensors, STATE))
        self.state[:, :4] = quat.normalize(orientation)
        self.covariance = np.zeros((self.sensors, STATE, STATE))
        u = self.state[:, :4]
        self.covariance[:, :4, :4] = self._r[:, None, None] * (
            np.eye(4) - u[:, :, None] * u[:, None, :]
        )
        self.covariance[:, 4:, 4:] = initial_rate_variance * np.eye(3)
        self.velocity_correction = velocity_correction
        self.noise_forgetting = noise_forgetting
        self.noise_floor = noise_floor
        self._last_posterior = self.state[:, :4].copy()
        self._since_update = 0.0

    def _process_noise(self, q: np.ndarray, dt: float) -> np.ndarray:
        """White angular acceleration: like a constant-velocity block, with ``dq = B dtheta``.

        ``B = R(q)[:, :3] / 2`` maps a small world rotation to the quaternion change, so the
        quaternion part ``B B^T`` stays tangent to the unit sphere.
        """
        b = 0.5 * right_matrix(q)[:, :, :3]
        qn = np.zeros((q.shape[0], STATE, STATE))
        qn[:, :4, :4] = dt**3 / 3.0 * (b @ b.transpose(0, 2, 1))
        qn[:, :4, 4:] = dt**2 / 2.0 * b
        qn[:, 4:, :4] = dt**2 / 2.0 * b.transpose(0, 2, 1)
        qn[:, 4:, 4:] = dt * np.eye(3)
        return self.angular_noise * qn

    def predict(self, dt: float) -> None:
        """Time update (2.8, 2.9) over ``dt`` seconds."""
        check_interval(dt)
        q, omega = self.state[:, :4], self.state[:, 4:]
        predicted, jac = spin_jacobian(q, omega, dt)
        self.covariance = jac @ self.covariance @ jac.transpose(0, 2, 1) + self._process_noise(
            predicted, dt
        )
        self.state = np.concatenate((quat.normalize(predicted), omega), axis=1)
        self._since_update += dt

    def update(self, measured: np.ndarray) -> None:
        """Correction with measured unit quaternions ``(S, 4)`` (either sign)."""
        z = np.asarray(measured, dtype=float)
        if z.shape != (self.sensors, 4):
            raise TrackingError(f"measurements must have shape ({self.sensors}, 4)")
        q = self.state[:, :4]
        z = np.where(np.sum(z * q, axis=1, keepdims=True) < 0.0, -z, z)
        h = np.broadcast_to(np.eye(4, STATE), (self.sensors, 4, STATE))
        x, p = _kalman_correction(self.state, self.covariance, h, z - q, self._r)
        self.state, self.covariance = _renormalize(x, p)
        if self.velocity_correction and self._since_update > 0.0:
            turn = quat.multiply(self.state[:, :4], quat.conjugate(self._last_posterior))
            self.state[:, 4:] = rotation_vector(turn) / self._since_update
        self._last_posterior = self.state[:, :4].copy()
        self._since_update = 0.0
        if self.noise_forgetting is not None:
            # Unit-quaternion noise and the projected covariance live in the 3 tangent directions.
            residual = np.sqrt(np.sum((z - self.state[:, :4]) ** 2, axis=1) / 3.0)
            posterior = np.trace(self.covariance[:, :4, :4], axis1=1, axis2=2) / 3.0
            self._r = residual_noise_estimate(
                self._r, residual, posterior, self.noise_forgetting, self.noise_floor
            )

    def apply_joint_limits(self, limits: JointLimits) -> None:
        """Pull the estimate toward the joints' allowed motions (seed §2.6 pseudo-measurements)."""
        flip = np.where(self.state[:, 3] < 0.0, -1.0, 1.0)
        sign = np.ones((self.sensors, STATE))
        sign[:, :4] = flip[:, None]
        x = self.state * sign
        p = self.covariance * sign[:, :, None] * sign[:, None, :]
        h, innovation = limits.rows(x)
        noise = np.full(self.sensors, limits.pseudo_noise)
        x, p = _kalman_correction(x, p, h, innovation, noise)
        self.state, self.covariance = _renormalize(x, p)

    def step(self, measured: np.ndarray, dt: float) -> np.ndarray:
        """Predict over ``dt`` then update; returns the filtered orientations ``(S, 4)``."""
        self.predict(dt)
        self.update(measured)
        return self.orientation

    def predict_ahead(self, latency: float) -> np.ndarray:
        """Orientations ``latency`` seconds ahead by the estimated spin; the state is untouched."""
        return quat.integrate(self.state[:, :4], self.state[:, 4:], latency)

    @property
    def orientation(self) -> np.ndarray:
        return self.state[:, :4].copy()

    @property
    def angular_velocity(self) -> np.ndarray:
        return self.state[:, 4:].copy()

    @property
    def measurement_noise(self) -> np.ndarray:
        """Current ``(S,)`` quaternion-component variances (adapted when forgetting is on)."""
        return self._r.copy()

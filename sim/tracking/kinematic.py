"""Batched linear Kalman filter for tracked positions (seed §2.3-2.4), many sensors at once.

Each sensor has a constant-velocity (order 2) or constant-acceleration (order 3) model per axis
with white noise on the highest derivative, and measures its position. With independent axes
and a diagonal measurement noise the covariance is block-diagonal, one small ``order x order``
block per sensor axis, so the filter keeps only the block's upper-triangle entries as rows of a
``(entries, sensors*3)`` array. Predict and update then are a dozen whole-array operations for
all sensors together instead of ``(S, n, n)`` matrix products; :attr:`covariance` assembles the
full matrices when asked.
"""

from __future__ import annotations

import numpy as np

from dve.sim.tracking.common import (
    TrackingError,
    check_forgetting,
    check_interval,
    kinematic_process_noise,
    kinematic_transition,
    residual_noise_estimate,
)

AXES = 3


def _upper_triangle(order: int) -> tuple[np.ndarray, np.ndarray]:
    """Row-major upper-triangle index pairs; the first ``order`` of them are the first row."""
    rows, cols = np.triu_indices(order)
    return rows, cols


class KinematicKalmanFilter:
    """Position tracking filter over ``S`` sensors; state per sensor ``[p, v(, a)]`` (seed order).

    ``process_noise`` is the spectral density of the white acceleration (or jerk) noise in
    m²/s³ (m²/s⁵); ``measurement_noise`` the position variance in m²; both broadcast to
    ``(S, 3)``. ``velocity_correction`` applies the seed's §2.4.6 step: after each update the
    derivatives are replaced by finite differences of the filtered positions. ``noise_forgetting``
    switches on the adaptive measurement noise (residual-based, forgetting factor in (0, 1)).
    ``initial_variance`` gives one variance per derivative; by default the position starts with
    the measurement variance and the derivatives with 1 (m/s)² and 100 (m/s²)².
    """

    def __init__(
        self,
        position: np.ndarray,
        *,
        order: int = 2,
        process_noise: float | np.ndarray = 1.0,
        measurement_noise: float | np.ndarray = 1e-6,
        initial_variance: tuple[float, ...] | None = None,
        velocity_correction: bool = False,
        noise_forgetting: float | None = None,
        noise_floor: float = 1e-12,
    ) -> None:
        position = np.asarray(position, dtype=float)
        if position.ndim != 2 or position.shape[1] != AXES:
            raise TrackingError(f"positions must have shape (S, 3), got {position.shape}")
        if order not in (2, 3):
            raise TrackingError(f"order must be 2 (constant velocity) or 3 (acceleration): {order}")
        check_forgetting(noise_forgetting)
        self.order = order
        self.sensors = position.shape[0]
        n = self.sensors * AXES
        self._q = self._per_axis(process_noise, "process noise")
        self._r = self._per_axis(measurement_noise, "measurement noise")
        if initial_variance is not None and (
            len(initial_variance) != order or min(initial_variance) <= 0.0
        ):
            raise TrackingError(f"need {order} positive initial variances, got {initial_variance}")
        self._rows, self._cols = _upper_triangle(order)
        self._x = np.zeros((order, n))
        self._x[0] = position.reshape(-1)
        self._c = np.zeros((self._rows.size, n))
        for entry, (i, j) in enumerate(zip(self._rows, self._cols, strict=True)):
            if i == j:
                # Default: the first measurement is as good as any, derivatives are unknown.
                default = self._r if i == 0 else (1.0, 100.0)[i - 1]
                self._c[entry] = default if initial_variance is None else initial_variance[i]
        self.velocity_correction = velocity_correction
        self.noise_forgetting = noise_forgetting
        self.noise_floor = noise_floor
        self._last_posterior = self._x.copy()
        self._since_update = np.zeros(n)
        self._cached_dt: float | None = None

    def _per_axis(self, value: float | np.ndarray, what: str) -> np.ndarray:
        try:
            flat = np.broadcast_to(np.asarray(value, dtype=float), (self.sensors, AXES))
        except ValueError as exc:
            raise TrackingError(f"{what} must broadcast to ({self.sensors}, 3)") from exc
        if not np.all(flat > 0.0):
            raise TrackingError(f"{what} must be positive")
        return flat.reshape(-1).copy()

    # -- model matrices, cached for the (usually constant) sample interval ---------------------

    def _model(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if dt != self._cached_dt:
            check_interval(dt)
            f = kinematic_transition(self.order, dt)
            i, j = self._rows, self._cols
            # P' = F P F^T on upper-triangle entries: entry (a, b) of P feeds (i, j) through
            # F[i,a] F[j,b], and an off-diagonal entry stands for both (a, b) and (b, a).
            g = f[i][:, i] * f[j][:, j] + np.where(i != j, 1.0, 0.0) * f[i][:, j] * f[j][:, i]
            q = kinematic_process_noise(self.order, dt)[i, j][:, None] * self._q
            self._cached = (f, g, q)
            self._cached_dt = dt
        return self._cached

    # -- filter cycle ---------------------------------------------------------------------------

    def predict(self, dt: float) -> None:
        """Time update (2.3, 2.4) over ``dt`` seconds for every sensor."""
        f, g, q = self._model(dt)
        self._x = f @ self._x
        self._c = g @ self._c + q
        if self.velocity_correction:
            self._since_update += dt

    def update(self, measured: np.ndarray, valid: np.ndarray | None = None) -> None:
        """Measurement update (2.5-2.7) with positions ``(S, 3)``; ``valid`` masks dropouts."""
        z = np.asarray(measured, dtype=float).reshape(-1)
        if z.size != self._x.shape[1]:
            raise TrackingError(f"measurements must have shape ({self.sensors}, 3)")
        c, k = self._c, self.order
        gain = c[:k] / (c[0] + self._r)
        mask = None if valid is None else np.repeat(np.asarray(valid, dtype=bool), AXES)
        if mask is not None:
            gain *= mask
        self._x += gain * (z - self._x[0])
        # P+ = P - K H P: entry (i, j) loses K_i * P_0j, and P_0i = c[i] for the first row.
        c -= c[self._rows] * gain[self._cols]
        if self.velocity_correction:
            self._correct_derivatives(mask)
        if self.noise_forgetting is not None:
            estimate = residual_noise_estimate(
                self._r, z - self._x[0], c[0], self.noise_forgetting, self.noise_floor
            )
            self._r = estimate if mask is None else np.where(mask, estimate, self._r)

    def _correct_derivatives(self, mask: np.ndarray | None) -> None:
        """Seed §2.4.6: derivatives become differences of filtered values over the interval."""
        fresh = self._since_update > 0.0
        if mask is not None:
            fresh &= mask
        elapsed = np.where(fresh, self._since_update, 1.0)
        for d in range(1, self.order):
            difference = (self._x[d - 1] - self._last_posterior[d - 1]) / elapsed
            self._x[d] = np.where(fresh, difference, self._x[d])
        self._last_posterior = np.where(fresh, self._x, self._last_posterior)
        self._since_update[fresh] = 0.0

    def step(self, measured: np.ndarray, dt: float) -> np.ndarray:
        """Predict over ``dt`` then update; returns the filtered positions ``(S, 3)``."""
        self.predict(dt)
        self.update(measured)
        return self.position

    def predict_ahead(self, latency: float | np.ndarray) -> np.ndarray:
        """Positions ``latency`` seconds ahead (predictive tracking); the state is untouched."""
        latency = np.asarray(latency, dtype=float)
        if latency.ndim == 0:
            return (kinematic_transition(self.order, float(latency))[0] @ self._x).reshape(-1, 3)
        ahead = np.repeat(latency.reshape(-1), AXES)
        powers = self._x[0] + ahead * self._x[1]
        if self.order == 3:
            powers = powers + 0.5 * ahead * ahead * self._x[2]
        return powers.reshape(-1, 3)

    # -- views ----------------------------------------------------------------------------------

    @property
    def position(self) -> np.ndarray:
        return self._x[0].reshape(-1, AXES).copy()

    @property
    def velocity(self) -> np.ndarray:
        return self._x[1].reshape(-1, AXES).copy()

    @property
    def state(self) -> np.ndarray:
        """``(S, 3*order)`` in the seed's order ``[px, py, pz, vx, vy, vz(, ax, ay, az)]``."""
        x = self._x.reshape(self.order, self.sensors, AXES)
        return x.transpose(1, 0, 2).reshape(self.sensors, -1).copy()

    @property
    def covariance(self) -> np.ndarray:
        """Full ``(S, 3*order, 3*order)`` covariances assembled from the per-axis blocks."""
        n = AXES * self.order
        full = np.zeros((self.sensors, n, n))
        blocks = self._c.reshape(-1, self.sensors, AXES)
        axis = np.arange(AXES)
        for entry, (i, j) in enumerate(zip(self._rows, self._cols, strict=True)):
            full[:, AXES * i + axis, AXES * j + axis] = blocks[entry]
            full[:, AXES * j + axis, AXES * i + axis] = blocks[entry]
        return full

    @property
    def measurement_noise(self) -> np.ndarray:
        """Current ``(S, 3)`` measurement variances (changes when noise adaptation is on)."""
        return self._r.reshape(-1, AXES).copy()

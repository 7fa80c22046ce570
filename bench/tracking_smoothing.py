"""Double exponential smoothing prediction (LaViola 2003): the cheap peer of Kalman prediction.

A comparison peer, so it lives with the benchmarks rather than in the package.

Two cascaded exponential averages estimate level and trend of each coordinate; extrapolating
them ``tau`` samples ahead costs a handful of operations per sample for any number of sensors,
against a Kalman filter's matrix algebra. Values are ``(S, d)`` arrays (positions, or any other
vector signal), one row per sensor.
"""

from __future__ import annotations

import numpy as np

from dve.sim.tracking.common import TrackingError, check_interval


class DoubleExponentialSmoother:
    """LaViola's DESP over ``S`` sensors sampled every ``sample_interval`` seconds.

    ``alpha`` in (0, 1) (scalar or one per sensor) weighs the newest sample: larger follows faster
    with less smoothing.
    """

    def __init__(
        self, initial: np.ndarray, *, alpha: float | np.ndarray, sample_interval: float
    ) -> None:
        initial = np.asarray(initial, dtype=float)
        if initial.ndim != 2:
            raise TrackingError(f"initial values must have shape (S, d), got {initial.shape}")
        alpha = np.asarray(alpha, dtype=float)
        if not np.all((alpha > 0.0) & (alpha < 1.0)):
            raise TrackingError(f"alpha must lie in (0, 1), got {alpha}")
        check_interval(sample_interval)
        self._alpha = alpha.reshape(-1, 1) if alpha.ndim else alpha
        self.sample_interval = sample_interval
        self._single = initial.copy()
        self._double = initial.copy()

    def update(self, measured: np.ndarray) -> None:
        """Feed one sample per sensor, ``(S, d)``."""
        a = self._alpha
        self._single += a * (np.asarray(measured, dtype=float) - self._single)
        self._double += a * (self._single - self._double)

    @property
    def smoothed(self) -> np.ndarray:
        """The current estimate (prediction zero samples ahead)."""
        return 2.0 * self._single - self._double

    def predict_ahead(self, latency: float) -> np.ndarray:
        """Values ``latency`` seconds ahead: level plus trend times ``latency`` in samples."""
        a = self._alpha
        trend = a * (latency / self.sample_interval) / (1.0 - a)
        return (2.0 + trend) * self._single - (1.0 + trend) * self._double

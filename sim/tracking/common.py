"""Shared pieces of the tracking filters (seed chapter 2): errors, the kinematic noise model and
the adaptive measurement-noise rule.

The filters themselves live in ``tracking_kinematic`` (batched linear Kalman filter for
positions) and ``tracking_orientation`` (quaternion EKF with joint-limit pseudo-measurements).
Their comparison peers, the same filter for one sensor in plain floats and double exponential
smoothing, are in ``bench/`` (``tracking_lean.py``, ``tracking_smoothing.py``).
"""

from __future__ import annotations

from math import factorial

import numpy as np

from dve.sim.errors import SimError


class TrackingError(SimError, ValueError):
    """A tracking filter was configured or fed with impossible values (shapes, noise, dt)."""


def kinematic_transition(order: int, dt: float) -> np.ndarray:
    """Transition matrix of one axis of a constant-velocity (2) or -acceleration (3) model.

    Entry ``(i, j)`` is ``dt**(j-i) / (j-i)!``: a Taylor step of the state derivatives.
    """
    f = np.zeros((order, order))
    for i in range(order):
        for j in range(i, order):
            f[i, j] = dt ** (j - i) / factorial(j - i)
    return f


def kinematic_process_noise(order: int, dt: float) -> np.ndarray:
    """Per-axis process noise for unit spectral density of white noise on the highest derivative.

    The continuous white-noise model (jerk for constant acceleration, acceleration for constant
    velocity) keeps the filter consistent when the sample interval varies, unlike a per-step
    variance; scale the result by the spectral density ``q``.
    """
    top = order - 1
    q = np.empty((order, order))
    for i in range(order):
        for j in range(order):
            p = 2 * top + 1 - i - j
            q[i, j] = dt**p / (factorial(top - i) * factorial(top - j) * p)
    return q


def residual_noise_estimate(
    variance: np.ndarray,
    residual: np.ndarray,
    posterior_variance: np.ndarray,
    forgetting: float,
    floor: float,
) -> np.ndarray:
    """Residual-based adaptive measurement variance (Akhlaghi et al. 2017).

    For the optimal filter ``E[(z - H x+)^2] = R - H P+ H^T``, so ``residual^2 + H P+ H^T`` is an
    unbiased sample of ``R``; an exponential forgetting average tracks a drifting sensor noise.
    Post-fit residuals are used instead of innovations because innovations also carry the
    motion-model error and would inflate ``R`` (more lag) exactly during fast moves.
    """
    sample = residual * residual + posterior_variance
    return np.maximum(forgetting * variance + (1.0 - forgetting) * sample, floor)


def check_forgetting(forgetting: float | None) -> None:
    """Reject forgetting factors outside (0, 1): they would not average or never adapt."""
    if forgetting is not None and not 0.0 < forgetting < 1.0:
        raise TrackingError(f"noise forgetting factor must lie in (0, 1), got {forgetting}")


def check_interval(dt: float) -> None:
    """Reject non-positive time steps: the models run forward in time only."""
    if not dt > 0.0:
        raise TrackingError(f"time step must be positive, got {dt}")

"""The constant-velocity position filter for a single sensor, in plain Python floats.

For one sensor a 6-state filter is a few dozen multiplications; numpy's per-call overhead
(about a microsecond per operation) would cost more than the arithmetic. The axes decouple into
2x2 covariance blocks ``(pp, pv, vv)`` with closed-form updates, run here on floats. When all
three axes share the same noise the three blocks are the same numbers (the covariance does not
depend on the data), so the tracker keeps one block for all axes until per-axis noise makes them
differ. It computes what :class:`~dve.sim.tracking.kinematic.KinematicKalmanFilter` computes
with ``order=2`` for one sensor (the tests hold them to each other): a comparison peer, so it
lives with the benchmarks rather than in the package.
"""

from __future__ import annotations

from collections.abc import Sequence

from dve.sim.tracking.common import TrackingError, check_forgetting, check_interval

AXES = 3

Block = tuple[float, float, float]


def _three(value: float | Sequence[float], what: str) -> list[float]:
    values = [float(value)] * AXES if isinstance(value, int | float) else [float(v) for v in value]
    if len(values) != AXES or min(values) <= 0.0:
        raise TrackingError(f"{what} must be one or three positive numbers, got {value}")
    return values


class LeanTracker:
    """One tracked position with a constant-velocity Kalman filter (same options as the batch)."""

    __slots__ = (
        "_axes",
        "_blocks",
        "_dt",
        "_last_posterior",
        "_noise_terms",
        "_q",
        "_r",
        "_since_update",
        "noise_floor",
        "noise_forgetting",
        "velocity_correction",
    )

    def __init__(
        self,
        position: Sequence[float],
        *,
        process_noise: float | Sequence[float] = 1.0,
        measurement_noise: float | Sequence[float] = 1e-6,
        initial_variance: tuple[float, float] | None = None,
        velocity_correction: bool = False,
        noise_forgetting: float | None = None,
        noise_floor: float = 1e-12,
    ) -> None:
        check_forgetting(noise_forgetting)
        if len(position) != AXES:
            raise TrackingError(f"position must have 3 components, got {position}")
        # Per axis (position, velocity): one tuple per axis keeps the loops to one zip each.
        self._axes = [(float(x), 0.0) for x in position]
        q = _three(process_noise, "process noise")
        r = _three(measurement_noise, "measurement noise")
        if initial_variance is not None and min(initial_variance) <= 0.0:
            raise TrackingError(f"initial variances must be positive, got {initial_variance}")
        shared = noise_forgetting is None and len(set(q)) == 1 and len(set(r)) == 1
        distinct = 1 if shared else AXES
        self._q, self._r = q[:distinct], r[:distinct]
        # Default as in the batch filter: position variance = measurement variance, velocity 1.
        pos_var, vel_var = initial_variance or (None, 1.0)
        self._blocks: list[Block] = [
            (ra if pos_var is None else float(pos_var), 0.0, float(vel_var)) for ra in self._r
        ]
        self.velocity_correction = velocity_correction
        self.noise_forgetting = noise_forgetting
        self.noise_floor = noise_floor
        self._since_update = 0.0
        self._last_posterior = self.position
        self._dt = 0.0
        self._noise_terms: list[Block] = []

    def predict(self, dt: float) -> None:
        """Time update over ``dt`` seconds."""
        if dt != self._dt:
            check_interval(dt)
            self._dt = dt
            self._noise_terms = [(q * dt**3 / 3.0, q * dt * dt / 2.0, q * dt) for q in self._q]
        dt2, dt2x = dt * dt, 2.0 * dt
        self._axes = [(x + dt * u, u) for x, u in self._axes]
        self._blocks = [
            (pp + dt2x * pv + dt2 * vv + q3, pv + dt * vv + q2, vv + q1)
            for (pp, pv, vv), (q3, q2, q1) in zip(self._blocks, self._noise_terms, strict=True)
        ]
        self._since_update += dt

    def update(self, measured: Sequence[float]) -> None:
        """Measurement update with a measured position (3 floats)."""
        gains = []
        blocks = []
        for (pp, pv, vv), r in zip(self._blocks, self._r, strict=True):
            inverse = 1.0 / (pp + r)
            kp, kv = pp * inverse, pv * inverse
            gains.append((kp, kv))
            blocks.append((pp - kp * pp, pv - kp * pv, vv - kv * pv))
        self._blocks = blocks
        if len(gains) == 1:
            gains *= AXES
        self._axes = [
            (x + kp * (z - x), u + kv * (z - x))
            for (x, u), z, (kp, kv) in zip(self._axes, measured, gains, strict=True)
        ]
        if self.velocity_correction and self._since_update > 0.0:
            # Seed §2.4.6: the velocity becomes the filtered displacement over the interval.
            elapsed = self._since_update
            self._axes = [
                (x, (x - x0) / elapsed)
                for (x, _), x0 in zip(self._axes, self._last_posterior, strict=True)
            ]
            self._last_posterior = self.position
        if self.noise_forgetting is not None:
            keep, floor = self.noise_forgetting, self.noise_floor
            rows = zip(self._r, measured, self._axes, blocks, strict=True)
            self._r = [
                max(keep * r + (1.0 - keep) * ((z - x) ** 2 + pp), floor)
                for r, z, (x, _), (pp, _, _) in rows
            ]
        self._since_update = 0.0

    def step(self, measured: Sequence[float], dt: float) -> list[float]:
        """Predict over ``dt`` then update; returns the filtered position."""
        self.predict(dt)
        self.update(measured)
        return self.position

    def predict_ahead(self, latency: float) -> list[float]:
        """Position ``latency`` seconds ahead; the state is untouched."""
        return [x + latency * u for x, u in self._axes]

    @property
    def position(self) -> list[float]:
        return [x for x, _ in self._axes]

    @property
    def velocity(self) -> list[float]:
        return [u for _, u in self._axes]

    @property
    def covariance_blocks(self) -> list[Block]:
        """Per-axis ``(pp, pv, vv)`` covariance entries, one per axis."""
        return self._blocks * (AXES // len(self._blocks))

    @property
    def measurement_noise(self) -> list[float]:
        """Current per-axis measurement variances (change when noise adaptation is on)."""
        return self._r * (AXES // len(self._r))

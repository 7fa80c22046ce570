"""The nine DIS dead-reckoning models (IEEE 1278.1 Annex E), vectorized over entities.

Every entity carries its own algorithm code; the extrapolation groups entities by what the
codes mean (moving or not, second order or not, world or body axes, rotating or not) with
boolean masks, so the cost is a handful of whole-array operations whatever the mix.

Conventions (the same as the Entity State PDU):

* orientation: body-to-world unit quaternions ``(x, y, z, w)``; :func:`extrapolate_euler`
  takes and returns DIS Euler angles ``(psi, theta, phi)`` instead;
* angular velocity: body axes, rad/s, for every algorithm;
* velocity and acceleration: world axes for the W models (2-5), body axes for the B models
  (6-9), where the acceleration is the rate of change of the body-axis velocity components
  (see :func:`dr_parameters`, which derives the PDU fields from a physical state).

The body-axis models use the closed-form matrices of the standard, with ``w = |omega|``,
``Omega`` the cross-product matrix of ``omega`` and ``x = w * dt``::

    DR = (1 - cos x)/w^2 * omega omega^T + cos x * I - sin x / w * Omega
    R1 = (x - sin x)/w^3 * omega omega^T + sin x / w * I + (1 - cos x)/w^2 * Omega
    R2 = (x^2/2 - cos x - x sin x + 1)/w^4 * omega omega^T
         + (cos x + x sin x - 1)/w^2 * I + (sin x - x cos x)/w^3 * Omega

``DR`` advances the world-to-body matrix, ``R1 = integral of exp(Omega t)`` and
``R2 = integral of t exp(Omega t)`` carry the body velocity and acceleration into a
displacement. The coefficients are evaluated by power series where ``x`` is small, where the
closed forms lose their digits to cancellation.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import factorial

import numpy as np

from dve.protocol.enums import DeadReckoningAlgorithm
from dve.sim import quat
from dve.sim.errors import SimError
from dve.sim.orientation import euler_to_quat, quat_to_euler
from dve.sim.physics.geometry import cross
from dve.sim.quat import from_rotation_vector


class DeadReckoningError(SimError, ValueError):
    """An algorithm code outside the DIS range 0-9, or arrays of mismatched length."""


#: DIS dead-reckoning algorithm codes (Entity State PDU byte 88, SISO-REF-010 UID 44).
DRAlgorithm = DeadReckoningAlgorithm


_CODES = len(DRAlgorithm)
_MOVES = np.zeros(_CODES, bool)
_MOVES[2:] = True
_ROTATES = np.zeros(_CODES, bool)
_ROTATES[[DRAlgorithm.RPW, DRAlgorithm.RVW, DRAlgorithm.RPB, DRAlgorithm.RVB]] = True
_SECOND_ORDER = np.zeros(_CODES, bool)
_SECOND_ORDER[[DRAlgorithm.RVW, DRAlgorithm.FVW, DRAlgorithm.RVB, DRAlgorithm.FVB]] = True
_BODY_AXES = np.zeros(_CODES, bool)
_BODY_AXES[6:] = True


def _series(k_to_coeff) -> np.ndarray:
    return np.array([k_to_coeff(k) for k in range(12)][::-1])


# Taylor coefficients (in x^2, highest first for Horner) of the coefficient functions divided
# by their leading power of dt; used where |x| < 1.
_SIN_X = _series(lambda k: (-1) ** k / factorial(2 * k + 1))  # sin x / x
_ONE_MINUS_COS = _series(lambda k: (-1) ** k / factorial(2 * k + 2))  # (1 - cos x) / x^2
_X_MINUS_SIN = _series(lambda k: (-1) ** k / factorial(2 * k + 3))  # (x - sin x) / x^3
_R2_I = _series(lambda k: (-1) ** k / (factorial(2 * k) * (2 * k + 2)))
_R2_OMEGA = _series(lambda k: (-1) ** k / (factorial(2 * k + 1) * (2 * k + 3)))
_R2_OUTER = _series(lambda k: (-1) ** k / (factorial(2 * k + 2) * (2 * k + 4)))


#: The six series in one table (rows in the order of ``_CLOSED``), for one Horner loop.
_SERIES = np.stack((_SIN_X, _ONE_MINUS_COS, _X_MINUS_SIN, _R2_I, _R2_OMEGA, _R2_OUTER))
#: Their closed forms, exact where |x| >= 1 (the series lose nothing to cancellation below).
_CLOSED = (
    lambda x: np.sin(x) / x,
    lambda x: (1.0 - np.cos(x)) / x**2,
    lambda x: (x - np.sin(x)) / x**3,
    lambda x: (np.cos(x) + x * np.sin(x) - 1.0) / x**2,
    lambda x: (np.sin(x) - x * np.cos(x)) / x**3,
    lambda x: (0.5 * x**2 - np.cos(x) - x * np.sin(x) + 1.0) / x**4,
)


def _coefficient_table(x: np.ndarray) -> np.ndarray:
    """All six coefficient functions of ``x`` as a ``(6, N)`` array: one Horner loop over
    the stacked series (a sixth of the array operations of six ``polyval`` calls)."""
    x2 = x * x
    out = np.repeat(_SERIES[:, :1], x.shape[0], axis=1)
    for k in range(1, _SERIES.shape[1]):
        out *= x2
        out += _SERIES[:, k:k + 1]
    big = np.flatnonzero(np.abs(x) >= 1.0)
    if big.size:
        xb = x[big]
        for row, closed in enumerate(_CLOSED):
            out[row, big] = closed(xb)
    return out


@dataclass(frozen=True)
class _Coefficients:
    """Scalar weights of ``omega omega^T``, ``I`` and ``Omega`` in DR, R1 and R2."""

    dr_outer: np.ndarray
    dr_identity: np.ndarray
    dr_omega: np.ndarray
    r1_outer: np.ndarray
    r1_identity: np.ndarray
    r1_omega: np.ndarray
    r2_outer: np.ndarray
    r2_identity: np.ndarray
    r2_omega: np.ndarray


def _coefficients(angular_velocity: np.ndarray, dt: np.ndarray) -> _Coefficients:
    w = np.linalg.norm(angular_velocity, axis=-1)
    x = w * dt
    sin_x, one_minus_cos, x_minus_sin, r2_i, r2_omega, r2_outer = _coefficient_table(x)
    t2, t3 = dt * dt, dt * dt * dt
    return _Coefficients(
        dr_outer=t2 * one_minus_cos,
        dr_identity=np.cos(x),
        dr_omega=-dt * sin_x,
        r1_outer=t3 * x_minus_sin,
        r1_identity=dt * sin_x,
        r1_omega=t2 * one_minus_cos,
        r2_outer=t2 * t2 * r2_outer,
        r2_identity=t2 * r2_i,
        r2_omega=t3 * r2_omega,
    )


def _apply(outer, identity, omega_coeff, w: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``(outer * w w^T + identity * I + omega_coeff * Omega) @ v`` row by row."""
    dot = np.sum(w * v, axis=-1)
    return (
        (outer * dot)[:, None] * w + identity[:, None] * v + omega_coeff[:, None] * cross(w, v)
    )


def rotation_matrices(
    angular_velocity: np.ndarray, dt: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The standard's ``DR``, ``R1`` and ``R2`` as ``(N, 3, 3)`` arrays (body angular velocity)."""
    w = np.atleast_2d(np.asarray(angular_velocity, dtype=float))
    dt = np.broadcast_to(np.asarray(dt, dtype=float), w.shape[:1])
    c = _coefficients(w, dt)
    outer = w[:, :, None] * w[:, None, :]
    skew = np.zeros((len(w), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2] = -w[:, 2], w[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = w[:, 2], -w[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = -w[:, 1], w[:, 0]
    eye = np.eye(3)

    def matrix(a, b, s):
        return a[:, None, None] * outer + b[:, None, None] * eye + s[:, None, None] * skew

    return (
        matrix(c.dr_outer, c.dr_identity, c.dr_omega),
        matrix(c.r1_outer, c.r1_identity, c.r1_omega),
        matrix(c.r2_outer, c.r2_identity, c.r2_omega),
    )


def validate_algorithms(codes: np.ndarray) -> None:
    """Raise :class:`DeadReckoningError` unless every code is a DIS algorithm (0-9)."""
    bad = (codes < 0) | (codes >= _CODES)
    if np.any(bad):
        raise DeadReckoningError(f"DIS dead-reckoning algorithms are 0-9, got {codes[bad][0]}")


def _codes(algorithm: np.ndarray | int, n: int) -> np.ndarray:
    codes = np.broadcast_to(np.asarray(algorithm), (n,)).astype(np.intp)
    validate_algorithms(codes)
    return codes


def _times(dt: np.ndarray | float, n: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(dt, dtype=float), (n,))


def extrapolate(
    algorithm: np.ndarray | int,
    position: np.ndarray,
    orientation: np.ndarray,
    velocity: np.ndarray,
    acceleration: np.ndarray,
    angular_velocity: np.ndarray,
    dt: np.ndarray | float,
) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``(N, 3)`` and orientations ``(N, 4)`` ``dt`` seconds after the given state.

    Codes 0 (other) and 1 (static) hold the state; see the module docstring for the rest.
    """
    n = len(position)
    codes = _codes(algorithm, n)
    dt = _times(dt, n)
    out_p = np.array(position, dtype=float, copy=True)
    out_q = np.array(orientation, dtype=float, copy=True)
    second = _SECOND_ORDER[codes]

    world = _MOVES[codes] & ~_BODY_AXES[codes]
    if _dense(world):  # masked times (0 for other rows) instead of gathers and scatters
        t = np.where(world, dt, 0.0)[:, None]
        accel = np.where((second & world)[:, None], acceleration, 0.0)
        out_p += velocity * t + 0.5 * accel * t * t
    elif (rows := _rows(world)) is not None:
        t = dt[rows, None]
        accel = np.where(second[rows, None], acceleration[rows], 0.0)
        out_p[rows] += velocity[rows] * t + 0.5 * accel * t * t

    body = _rows(_BODY_AXES[codes])
    if body is not None:
        w = angular_velocity[body]
        c = _coefficients(w, dt[body])
        local = _apply(c.r1_outer, c.r1_identity, c.r1_omega, w, velocity[body])
        accel = np.where(second[body, None], acceleration[body], 0.0)
        local += _apply(c.r2_outer, c.r2_identity, c.r2_omega, w, accel)
        out_p[body] += quat.rotate(orientation[body], local)

    spin = _ROTATES[codes]
    if _dense(spin):  # a zero rotation vector turns the other rows by the identity
        turn = from_rotation_vector(angular_velocity * np.where(spin, dt, 0.0)[:, None])
        turned = quat.normalize(quat.multiply(out_q, turn))
        out_q = turned if spin.all() else np.where(spin[:, None], turned, out_q)
    elif (rows := _rows(spin)) is not None:
        turn = from_rotation_vector(angular_velocity[rows] * dt[rows, None])
        out_q[rows] = quat.normalize(quat.multiply(orientation[rows], turn))
    return out_p, out_q


def _dense(mask: np.ndarray) -> bool:
    """Whether to compute a model over every row and mask the rest out: cheaper than
    gathering and scattering once it holds a quarter of them (mixed-algorithm worlds)."""
    return 4 * np.count_nonzero(mask) >= mask.size > 0


def _rows(mask: np.ndarray) -> np.ndarray | slice | None:
    """The rows of ``mask``: None when none, a whole slice when all, else their indices."""
    if mask.all():
        return slice(None) if mask.size else None
    rows = np.flatnonzero(mask)
    return rows if rows.size else None


def extrapolate_velocity(
    algorithm: np.ndarray | int,
    orientation: np.ndarray,
    velocity: np.ndarray,
    acceleration: np.ndarray,
    angular_velocity: np.ndarray,
    dt: np.ndarray | float,
) -> np.ndarray:
    """World-axis velocity of the extrapolated path ``dt`` after the state (its time derivative)."""
    n = len(velocity)
    codes = _codes(algorithm, n)
    dt = _times(dt, n)
    accel = np.where(_SECOND_ORDER[codes, None], acceleration, 0.0)
    local = np.where(_MOVES[codes, None], velocity + accel * dt[:, None], 0.0)
    body = np.flatnonzero(_BODY_AXES[codes])
    if body.size:
        turn = from_rotation_vector(angular_velocity[body] * dt[body, None])
        axes = quat.multiply(orientation[body], turn)
        local[body] = quat.rotate(axes, local[body])
    return local


def extrapolate_euler(
    algorithm: np.ndarray | int,
    position: np.ndarray,
    euler: np.ndarray,
    velocity: np.ndarray,
    acceleration: np.ndarray,
    angular_velocity: np.ndarray,
    dt: np.ndarray | float,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`extrapolate` with orientation as DIS Euler angles (psi, theta, phi) in and out."""
    p, q = extrapolate(
        algorithm, position, euler_to_quat(euler), velocity, acceleration, angular_velocity, dt
    )
    return p, quat_to_euler(q)


def dr_parameters(
    algorithm: np.ndarray | int,
    orientation: np.ndarray,
    velocity: np.ndarray,
    acceleration: np.ndarray,
    angular_velocity: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PDU fields (velocity, acceleration, body angular velocity) from a physical state.

    Inputs are world-axis velocity, acceleration and angular velocity (what the physics
    keeps). The B models want body-axis velocity and the rate of change of its components,
    ``R^T a - omega_b x v_b``, which differs from the rotated world acceleration by the
    centripetal term; sending the wrong one makes a steady turn spiral.
    """
    n = len(velocity)
    codes = _codes(algorithm, n)
    inverse = quat.conjugate(orientation)
    w_body = quat.rotate(inverse, angular_velocity)
    v = np.array(velocity, dtype=float, copy=True)
    a = np.array(acceleration, dtype=float, copy=True)
    body = np.flatnonzero(_BODY_AXES[codes])
    if body.size:
        v[body] = quat.rotate(inverse[body], velocity[body])
        a[body] = quat.rotate(inverse[body], acceleration[body]) - cross(w_body[body], v[body])
    return v, a, w_body


@dataclass
class DRState:
    """One dead-reckoning state per row: what an Entity State PDU tells receivers.

    ``time`` is when the state was valid; the other fields follow the module conventions.
    """

    algorithm: np.ndarray  # (N,) int
    time: np.ndarray  # (N,) s
    position: np.ndarray  # (N, 3)
    orientation: np.ndarray  # (N, 4)
    velocity: np.ndarray  # (N, 3)
    acceleration: np.ndarray  # (N, 3)
    angular_velocity: np.ndarray  # (N, 3) body axes

    @classmethod
    def empty(cls, n: int) -> DRState:
        """``n`` static rows at the origin with identity orientation."""
        return cls(
            algorithm=np.full(n, DRAlgorithm.STATIC, np.int8),
            time=np.zeros(n),
            position=np.zeros((n, 3)),
            orientation=np.tile(quat.IDENTITY, (n, 1)),
            velocity=np.zeros((n, 3)),
            acceleration=np.zeros((n, 3)),
            angular_velocity=np.zeros((n, 3)),
        )

    def __len__(self) -> int:
        return len(self.time)

    def at(self, now: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Extrapolated positions and orientations at time ``now``."""
        return extrapolate(
            self.algorithm,
            self.position,
            self.orientation,
            self.velocity,
            self.acceleration,
            self.angular_velocity,
            now - self.time,
        )

    def velocity_at(self, now: float | np.ndarray) -> np.ndarray:
        """World-axis velocities of the extrapolated paths at time ``now``."""
        return extrapolate_velocity(
            self.algorithm,
            self.orientation,
            self.velocity,
            self.acceleration,
            self.angular_velocity,
            now - self.time,
        )

    def take(self, rows: np.ndarray) -> DRState:
        """A new state holding copies of the given rows."""
        return DRState(**{name: value[rows] for name, value in self.fields().items()})

    def put(self, rows: np.ndarray, other: DRState) -> None:
        """Overwrite the given rows with the rows of ``other`` (in order)."""
        for name, value in self.fields().items():
            value[rows] = getattr(other, name)

    def fields(self) -> dict[str, np.ndarray]:
        """The field arrays by name."""
        return {
            "algorithm": self.algorithm,
            "time": self.time,
            "position": self.position,
            "orientation": self.orientation,
            "velocity": self.velocity,
            "acceleration": self.acceleration,
            "angular_velocity": self.angular_velocity,
        }

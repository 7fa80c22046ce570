"""Orientation EKF: Jacobian, unit quaternions, spin tracking, batching, joint limits."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from dve.sim import quat
from dve.sim.tracking.common import TrackingError
from dve.sim.tracking.orientation import (
    JointLimits,
    OrientationEKF,
    left_matrix,
    right_matrix,
    rotation_vector,
    spin_jacobian,
)

DT = 1.0 / 90.0
NOISE = 0.01

finite = st.floats(-1.0, 1.0, allow_nan=False)
quats = arrays(float, (3, 4), elements=finite).filter(
    lambda a: np.all(np.linalg.norm(a, axis=1) > 0.1)
)


@given(quats, quats)
@settings(max_examples=50, deadline=None)
def test_product_matrices_reproduce_the_hamilton_product(a: np.ndarray, b: np.ndarray) -> None:
    a, b = quat.normalize(a), quat.normalize(b)
    expected = quat.multiply(a, b)
    np.testing.assert_allclose(np.einsum("sij,sj->si", left_matrix(a), b), expected, atol=1e-12)
    np.testing.assert_allclose(np.einsum("sij,sj->si", right_matrix(b), a), expected, atol=1e-12)


@given(arrays(float, (3, 3), elements=finite), st.floats(0.0, 3.1))
@settings(max_examples=50, deadline=None)
def test_rotation_vector_inverts_axis_angle(axis: np.ndarray, angle: float) -> None:
    axis = axis + np.array([0.0, 0.0, 2.0])  # keep clear of the zero vector
    q = quat.from_axis_angle(axis, np.full(3, angle))
    unit = axis / np.linalg.norm(axis, axis=1, keepdims=True)
    np.testing.assert_allclose(rotation_vector(q), unit * angle, atol=1e-9)
    np.testing.assert_allclose(rotation_vector(-q), unit * angle, atol=1e-9)


def test_spin_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(0)
    q = quat.normalize(rng.normal(size=(4, 4)))
    omega = rng.normal(size=(4, 3)) * 3.0
    omega[0] = 0.0
    x = np.concatenate((q, omega), axis=1)
    predicted, jac = spin_jacobian(q, omega, 0.02)
    np.testing.assert_allclose(predicted, quat.integrate(q, omega, 0.02), atol=1e-12)
    for i in range(7):
        e = np.zeros(7)
        e[i] = 1e-6
        plus, _ = spin_jacobian((x + e)[:, :4], (x + e)[:, 4:], 0.02)
        minus, _ = spin_jacobian((x - e)[:, :4], (x - e)[:, 4:], 0.02)
        np.testing.assert_allclose(jac[:, :4, i], (plus - minus) / 2e-6, atol=1e-8)


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(2.0 * np.arccos(np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0)))


def spinning(sensors: int, samples: int, seed: int = 0):
    """Truth and 0.01-per-component noisy quaternions of objects spinning at up to 2 turns/s."""
    rng = np.random.default_rng(seed)
    omega = rng.normal(size=(sensors, 3))
    omega *= rng.uniform(2.0, 12.0, (sensors, 1)) / np.linalg.norm(omega, axis=1, keepdims=True)
    q = quat.normalize(rng.normal(size=(sensors, 4)))
    truth = []
    for _ in range(samples):
        q = quat.integrate(q, omega, DT)
        truth.append(q)
    truth = np.array(truth)
    noisy = quat.normalize(truth + rng.normal(0.0, NOISE, truth.shape))
    noisy *= np.where(rng.random((samples, sensors, 1)) < 0.5, -1.0, 1.0)  # either sign
    return omega, truth, noisy


def test_ekf_tracks_a_spinning_object_with_unit_quaternions() -> None:
    omega, truth, noisy = spinning(6, 500)
    lead = round(0.05 / DT)
    ekf = OrientationEKF(noisy[0], angular_noise=1.0, measurement_noise=NOISE**2)
    filtered, ahead = [], []
    for z in noisy[1:]:
        ekf.step(z, DT)
        np.testing.assert_allclose(np.linalg.norm(ekf.orientation, axis=1), 1.0, atol=1e-12)
        filtered.append(ekf.orientation)
        ahead.append(ekf.predict_ahead(lead * DT))
    filtered, ahead = np.array(filtered), np.array(ahead)
    settled = slice(100, None)
    raw = angle_deg(noisy[1:][settled], truth[1:][settled]).mean()
    assert angle_deg(filtered[settled], truth[1:][settled]).mean() < 0.8 * raw
    np.testing.assert_allclose(ekf.angular_velocity, omega, atol=0.6)
    hold = angle_deg(noisy[1:-lead][100:], truth[1 + lead :][100:]).mean()
    assert angle_deg(ahead[:-lead][100:], truth[1 + lead :][100:]).mean() < 0.4 * hold


@pytest.mark.parametrize("options", [{}, {"velocity_correction": True}, {"noise_forgetting": 0.98}])
def test_batched_ekf_equals_per_sensor_filters(options: dict) -> None:
    _, _, noisy = spinning(3, 120, seed=1)
    r = np.array([1e-4, 4e-4, 2e-4])
    batch = OrientationEKF(noisy[0], measurement_noise=r, **options)
    singles = [
        OrientationEKF(noisy[0, s : s + 1], measurement_noise=r[s], **options) for s in range(3)
    ]
    for z in noisy[1:]:
        batch.step(z, DT)
        for s in range(3):
            singles[s].step(z[s : s + 1], DT)
    for s in range(3):
        np.testing.assert_allclose(batch.state[s], singles[s].state[0], atol=1e-12)
        np.testing.assert_allclose(batch.covariance[s], singles[s].covariance[0], atol=1e-12)


def test_velocity_correction_sets_the_rate_from_the_filtered_turn() -> None:
    _, _, noisy = spinning(2, 10, seed=2)
    ekf = OrientationEKF(noisy[0], velocity_correction=True)
    before = ekf.orientation
    ekf.step(noisy[1], DT)
    turn = quat.multiply(ekf.orientation, quat.conjugate(before))
    np.testing.assert_allclose(ekf.angular_velocity, rotation_vector(turn) / DT, atol=1e-9)


def test_adaptive_noise_moves_toward_the_sensor_noise() -> None:
    _, _, noisy = spinning(4, 1500, seed=3)
    ekf = OrientationEKF(noisy[0], measurement_noise=1e-2, noise_forgetting=0.99)
    for z in noisy[1:]:
        ekf.step(z, DT)
    assert np.all(ekf.measurement_noise < 4.0 * NOISE**2)
    assert np.all(ekf.measurement_noise > 0.25 * NOISE**2)


def hinge_limits(sensors: int, lo: float, hi: float) -> JointLimits:
    """1-DOF hinges about z: x and y locked, rotation about z limited to [lo, hi]."""
    locked = np.broadcast_to(np.eye(3)[:2], (sensors, 2, 3)).copy()
    return JointLimits(
        locked_axes=locked,
        limit_axis=np.broadcast_to([0.0, 0.0, 1.0], (sensors, 3)).copy(),
        limit_angles=np.broadcast_to([lo, hi], (sensors, 2)).copy(),
    )


def test_joint_limits_keep_a_hinge_on_its_axis_and_inside_its_range() -> None:
    rng = np.random.default_rng(4)
    sensors, hi = 4, np.radians(30.0)
    angle = np.linspace(0.0, np.radians(60.0), 200)  # swings past its 30 degree limit
    truth = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), angle)
    noisy = quat.normalize(truth[:, None, :] + rng.normal(0.0, 0.02, (200, sensors, 4)))
    free = OrientationEKF(noisy[0], measurement_noise=0.02**2)
    limited = OrientationEKF(noisy[0], measurement_noise=0.02**2)
    limits = hinge_limits(sensors, -np.radians(90.0), hi)
    off_free, off_limited = [], []
    for z in noisy[1:]:
        free.step(z, DT)
        limited.step(z, DT)
        limited.apply_joint_limits(limits)
        off_free.append(np.abs(rotation_vector(free.orientation)[:, :2]).mean())
        off_limited.append(np.abs(rotation_vector(limited.orientation)[:, :2]).mean())
    assert np.mean(off_limited) < 0.2 * np.mean(off_free)
    np.testing.assert_allclose(np.linalg.norm(limited.orientation, axis=1), 1.0, atol=1e-12)
    turned = rotation_vector(limited.orientation)[:, 2]
    assert np.all(turned < hi + np.radians(1.0))
    assert np.all(rotation_vector(free.orientation)[:, 2] > hi + np.radians(10.0))


def test_bad_orientation_inputs_raise_tracking_error() -> None:
    with pytest.raises(TrackingError):
        OrientationEKF(np.zeros((2, 3)))
    with pytest.raises(TrackingError):
        OrientationEKF(np.tile(quat.IDENTITY, (2, 1))).update(np.zeros((3, 4)))
    with pytest.raises(TrackingError):
        OrientationEKF(np.tile(quat.IDENTITY, (2, 1)), measurement_noise=0.0)

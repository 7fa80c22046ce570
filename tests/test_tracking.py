"""Position tracking filters: accuracy on noisy tracks, filterpy equivalence, batching."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from dve.sim.tracking.common import TrackingError, kinematic_transition
from dve.sim.tracking.kinematic import KinematicKalmanFilter

from tracking_lean import LeanTracker
from tracking_smoothing import DoubleExponentialSmoother

DT = 1.0 / 90.0
NOISE = 1e-3


def noisy_tracks(
    sensors: int, samples: int, seed: int = 0, top_hz: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """True ``(T, S, 3)`` hand-like positions (sums of 0.2 Hz to ``top_hz`` sines), 1 mm noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(samples)[:, None, None] * DT
    freq = rng.uniform(0.2, top_hz, (4, sensors, 3))
    amp = rng.uniform(0.02, 0.1, (4, sensors, 3))
    phase = rng.uniform(0, 2 * np.pi, (4, sensors, 3))
    truth = sum(amp[i] * np.sin(2 * np.pi * freq[i] * t + phase[i]) for i in range(4))
    return truth, truth + rng.normal(0.0, NOISE, truth.shape)


def run_filter(kf: KinematicKalmanFilter, measured: np.ndarray, latency: float = 0.0):
    filtered, ahead = [], []
    for z in measured:
        kf.step(z, DT)
        filtered.append(kf.position)
        ahead.append(kf.predict_ahead(latency))
    return np.array(filtered), np.array(ahead)


def mean_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(a - b, axis=-1)))


def test_filtered_error_is_below_raw_error() -> None:
    truth, measured = noisy_tracks(20, 900, top_hz=1.0)
    kf = KinematicKalmanFilter(measured[0], process_noise=0.5, measurement_noise=NOISE**2)
    filtered, _ = run_filter(kf, measured)
    settled = slice(90, None)
    raw = mean_error(measured[settled], truth[settled])
    assert mean_error(filtered[settled], truth[settled]) < 0.9 * raw


def test_prediction_50ms_ahead_beats_holding_the_last_sample() -> None:
    truth, measured = noisy_tracks(20, 900, seed=1)
    lead = round(0.05 / DT)
    kf = KinematicKalmanFilter(measured[0], process_noise=5.0, measurement_noise=NOISE**2)
    _, ahead = run_filter(kf, measured, latency=lead * DT)
    settled = slice(90, -lead)
    future = truth[90 + lead :]
    hold = mean_error(measured[settled], future)
    assert mean_error(ahead[settled], future) < 0.5 * hold


def filterpy_twin(order: int, q: float, r: np.ndarray, x0: np.ndarray, p0: np.ndarray):
    kf = KalmanFilter(dim_x=3 * order, dim_z=3)
    kf.F = np.kron(kinematic_transition(order, DT), np.eye(3))
    kf.H = np.eye(3, 3 * order)
    kf.Q = Q_continuous_white_noise(order, DT, q, block_size=3, order_by_dim=False)
    kf.R = np.diag(r)
    kf.x = x0.reshape(-1, 1).copy()
    kf.P = p0.copy()
    return kf


@pytest.mark.parametrize("order", [2, 3])
def test_matches_filterpy_on_the_same_linear_problem(order: int) -> None:
    _, measured = noisy_tracks(3, 300, seed=2)
    q = np.array([0.5, 3.0, 20.0])
    r = np.array([[1e-6, 4e-6, 2e-6], [1e-5, 1e-6, 1e-6], [3e-6, 3e-6, 3e-6]])
    ours = KinematicKalmanFilter(
        measured[0], order=order, process_noise=q[:, None], measurement_noise=r
    )
    twins = [filterpy_twin(order, q[s], r[s], ours.state[s], ours.covariance[s]) for s in range(3)]
    for z in measured[1:]:
        ours.predict(DT)
        ours.update(z)
        for s, twin in enumerate(twins):
            twin.predict()
            twin.update(z[s])
            np.testing.assert_allclose(ours.state[s], twin.x.ravel(), rtol=0, atol=1e-9)
            np.testing.assert_allclose(ours.covariance[s], twin.P, rtol=1e-9, atol=1e-15)


def test_lean_tracker_matches_filterpy() -> None:
    _, measured = noisy_tracks(1, 300, seed=3)
    lean = LeanTracker(measured[0, 0], process_noise=4.0, measurement_noise=NOISE**2)
    x0 = np.concatenate((measured[0, 0], np.zeros(3)))
    twin = filterpy_twin(2, 4.0, np.full(3, NOISE**2), x0, np.diag([NOISE**2] * 3 + [1.0] * 3))
    for z in measured[1:, 0]:
        lean.step(z.tolist(), DT)
        twin.predict()
        twin.update(z)
        np.testing.assert_allclose(lean.position + lean.velocity, twin.x.ravel(), atol=1e-9)
    np.testing.assert_allclose(lean.covariance_blocks[0], twin.P[[0, 0, 3], [0, 3, 3]], rtol=1e-9)


OPTIONS = [
    {},
    {"velocity_correction": True},
    {"noise_forgetting": 0.98},
    {"velocity_correction": True, "noise_forgetting": 0.95},
]


@pytest.mark.parametrize("options", OPTIONS)
def test_batched_equals_per_sensor_filters(options: dict) -> None:
    _, measured = noisy_tracks(4, 200, seed=4, top_hz=0.5)
    q = np.array([[1.0], [5.0], [0.2], [30.0]])
    r = np.array([1e-6, 5e-6, 2e-6, 1e-6])[:, None]
    batch = KinematicKalmanFilter(measured[0], process_noise=q, measurement_noise=r, **options)
    singles = [
        KinematicKalmanFilter(
            measured[0, s : s + 1], process_noise=q[s], measurement_noise=r[s], **options
        )
        for s in range(4)
    ]
    leans = [
        LeanTracker(
            measured[0, s],
            process_noise=float(q[s, 0]),
            measurement_noise=float(r[s, 0]),
            **options,
        )
        for s in range(4)
    ]
    for z in measured[1:]:
        batch.step(z, DT)
        for s in range(4):
            singles[s].step(z[s : s + 1], DT)
            leans[s].step(z[s].tolist(), DT)
    for s in range(4):
        np.testing.assert_allclose(batch.state[s], singles[s].state[0], rtol=0, atol=1e-11)
        np.testing.assert_allclose(batch.covariance[s], singles[s].covariance[0], rtol=1e-9)
        np.testing.assert_allclose(batch.state[s], leans[s].position + leans[s].velocity, atol=1e-9)
        np.testing.assert_allclose(
            batch.measurement_noise[s], leans[s].measurement_noise, rtol=1e-6
        )


@pytest.mark.parametrize("order", [2, 3])
def test_velocity_correction_uses_the_filtered_displacement(order: int) -> None:
    _, measured = noisy_tracks(3, 50, seed=5)
    kf = KinematicKalmanFilter(measured[0], order=order, velocity_correction=True)
    before = kf.state
    kf.step(measured[1], DT)
    after = kf.state
    np.testing.assert_allclose(after[:, 3:6], (after[:, :3] - before[:, :3]) / DT, atol=1e-12)
    if order == 3:
        np.testing.assert_allclose(after[:, 6:], (after[:, 3:6] - before[:, 3:6]) / DT)


def test_adaptive_measurement_noise_finds_the_sensor_noise() -> None:
    # The rule assumes a consistent motion model: slow tracks for the tuned process noise.
    _, measured = noisy_tracks(10, 3000, seed=6, top_hz=0.5)
    kf = KinematicKalmanFilter(
        measured[0], process_noise=1.0, measurement_noise=1e-4, noise_forgetting=0.995
    )
    run_filter(kf, measured)
    estimate = kf.measurement_noise
    assert np.all(estimate > 0.5 * NOISE**2)
    assert np.all(estimate < 2.0 * NOISE**2)


def test_dropped_samples_keep_the_prediction() -> None:
    _, measured = noisy_tracks(3, 20, seed=7)
    kf = KinematicKalmanFilter(measured[0])
    kf.step(measured[1], DT)
    kf.predict(DT)
    prior, prior_cov = kf.state, kf.covariance
    kf.update(measured[2], valid=np.array([True, False, True]))
    np.testing.assert_array_equal(kf.state[1], prior[1])
    np.testing.assert_array_equal(kf.covariance[1], prior_cov[1])
    assert not np.allclose(kf.state[0], prior[0])


def test_predict_ahead_leaves_the_state_alone() -> None:
    _, measured = noisy_tracks(2, 30, seed=8)
    kf = KinematicKalmanFilter(measured[0], order=3)
    for z in measured[1:]:
        kf.step(z, DT)
    state = kf.state
    ahead = kf.predict_ahead(0.05)
    np.testing.assert_array_equal(kf.state, state)
    p, v, a = state[:, :3], state[:, 3:6], state[:, 6:]
    np.testing.assert_allclose(ahead, p + 0.05 * v + 0.5 * 0.05**2 * a)
    np.testing.assert_allclose(kf.predict_ahead(np.array([0.05, 0.0]))[1], p[1])


@pytest.mark.parametrize(
    "make",
    [
        lambda: KinematicKalmanFilter(np.zeros((2, 2))),
        lambda: KinematicKalmanFilter(np.zeros((2, 3)), order=4),
        lambda: KinematicKalmanFilter(np.zeros((2, 3)), measurement_noise=-1.0),
        lambda: KinematicKalmanFilter(np.zeros((2, 3)), process_noise=np.ones(2)),
        lambda: KinematicKalmanFilter(np.zeros((2, 3)), noise_forgetting=1.0),
        lambda: KinematicKalmanFilter(np.zeros((2, 3))).predict(0.0),
        lambda: KinematicKalmanFilter(np.zeros((2, 3))).update(np.zeros((3, 3))),
        lambda: LeanTracker([0.0, 0.0]),
        lambda: LeanTracker([0.0, 0.0, 0.0], measurement_noise=[1.0, 0.0, 1.0]),
        lambda: DoubleExponentialSmoother(np.zeros((2, 3)), alpha=1.0, sample_interval=DT),
    ],
)
def test_impossible_configurations_raise_tracking_error(make) -> None:
    with pytest.raises(TrackingError):
        make()


def test_double_exponential_smoothing_extrapolates_a_ramp_exactly() -> None:
    t = np.arange(400)[:, None, None] * DT
    slope = np.array([[0.3, -1.0, 2.0], [0.0, 0.5, -0.2]])
    ramp = 0.1 + slope * t
    des = DoubleExponentialSmoother(ramp[0], alpha=np.array([0.3, 0.6]), sample_interval=DT)
    for z in ramp[1:]:
        des.update(z)
    np.testing.assert_allclose(des.smoothed, ramp[-1], atol=1e-9)
    np.testing.assert_allclose(des.predict_ahead(0.05), 0.1 + slope * (t[-1] + 0.05), atol=1e-9)


def test_double_exponential_smoothing_prediction_beats_holding() -> None:
    truth, measured = noisy_tracks(20, 900, seed=9)
    lead = round(0.05 / DT)
    des = DoubleExponentialSmoother(measured[0], alpha=0.3, sample_interval=DT)
    ahead = []
    for z in measured:
        des.update(z)
        ahead.append(des.predict_ahead(lead * DT))
    settled = slice(90, -lead)
    future = truth[90 + lead :]
    assert mean_error(np.array(ahead)[settled], future) < mean_error(measured[settled], future)

"""Predictive tracking: accuracy and cost of the Kalman filters against hold-last-sample, double
exponential smoothing (LaViola 2003) and filterpy.

Motion: human-like head/hand tracks at 90 Hz with 1 mm noise (sums of 0.1-3 Hz sinusoids with
amplitudes falling with frequency, plus occasional fast 0.25 s reaches/turns), scaled so that the
true 50 ms displacement averages 36 mm (the README's hold-last-sample reference). Every method's
parameter is tuned by grid search on half of the tracks and scored on the other half.

    python bench/bench_tracking.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from dve.sim.tracking.kinematic import KinematicKalmanFilter

from tracking_lean import LeanTracker
from tracking_smoothing import DoubleExponentialSmoother

RATE = 90.0
DT = 1.0 / RATE
NOISE = 1e-3
LATENCY = 0.05
HALF_STEPS_AHEAD = round(2 * LATENCY * RATE)  # 50 ms = 4.5 samples = 9 steps of the half grid
REFERENCE_DISPLACEMENT = 0.036


def human_motion(sensors: int, seconds: float, rng: np.random.Generator) -> np.ndarray:
    """Positions ``(T, S, 3)`` sampled at 90 Hz plus 50 ms of extra samples for the future."""
    t = np.arange(0.0, seconds + 2 * LATENCY, DT / 2)  # half-step grid: truth at t + 50 ms
    freqs = rng.uniform(0.1, 3.0, (8, sensors, 3))
    amps = rng.uniform(0.3, 1.0, (8, sensors, 3)) / (1.0 + 3.0 * freqs)
    phases = rng.uniform(0.0, 2 * np.pi, (8, sensors, 3))
    motion = np.zeros((t.size, sensors, 3))
    for k in range(8):
        motion += amps[k] * np.sin(2 * np.pi * freqs[k] * t[:, None, None] + phases[k])
    for s in range(sensors):  # occasional fast moves: smooth 0.25 s steps every ~3 s
        for start in np.cumsum(rng.exponential(3.0, int(seconds / 2) + 2)):
            step = rng.normal(0.0, 0.15, 3)
            motion[:, s] += step / (1.0 + np.exp(-(t[:, None] - start) / 0.04))
    ahead = HALF_STEPS_AHEAD
    displacement = np.linalg.norm(motion[ahead:] - motion[:-ahead], axis=-1).mean()
    return motion * (REFERENCE_DISPLACEMENT / displacement)


def split_now_future(motion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Truth at the 90 Hz sample times and exactly 50 ms later (half-step grid, 4.5 samples)."""
    future = motion[HALF_STEPS_AHEAD::2]
    return motion[::2][: future.shape[0]], future


def errors_mm(estimate: np.ndarray, truth: np.ndarray, settle: int) -> float:
    return float(np.mean(np.linalg.norm(estimate[settle:] - truth[settle:], axis=-1)) * 1e3)


def run_kf(measured: np.ndarray, order: int, q: float, **options) -> tuple[np.ndarray, np.ndarray]:
    kf = KinematicKalmanFilter(
        measured[0], order=order, process_noise=q, measurement_noise=NOISE**2, **options
    )
    filtered = np.empty_like(measured)
    ahead = np.empty_like(measured)
    for k, z in enumerate(measured):
        if k:
            kf.predict(DT)
        kf.update(z)
        filtered[k] = kf.position
        ahead[k] = kf.predict_ahead(LATENCY)
    return filtered, ahead


def run_des(measured: np.ndarray, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    des = DoubleExponentialSmoother(measured[0], alpha=alpha, sample_interval=DT)
    filtered = np.empty_like(measured)
    ahead = np.empty_like(measured)
    for k, z in enumerate(measured):
        des.update(z)
        filtered[k] = des.smoothed
        ahead[k] = des.predict_ahead(LATENCY)
    return filtered, ahead


def tune(name, grid, run, tune_set, test_set, settle):
    """Pick the grid value with the least 50 ms error on the tuning tracks; score on the rest."""
    _, fut_t, meas_t = tune_set
    scores = []
    for value in grid:
        scores.append(errors_mm(run(meas_t, value)[1], fut_t, settle))
        print(f"  {name} {value:10.4g}: {scores[-1]:6.2f} mm", flush=True)
    best = grid[int(np.argmin(scores))]
    now, fut, meas = test_set
    filtered, ahead = run(meas, best)
    return best, errors_mm(filtered, now, settle), errors_mm(ahead, fut, settle)


def per_step_us(fn, steps: int, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn(steps)
        best = min(best, (time.perf_counter() - start) / steps)
    return best * 1e6


def cost(steps: int, repeats: int) -> dict[str, float]:
    rng = np.random.default_rng(7)
    zs = rng.normal(0.0, 0.1, (steps, 3))
    zlists = zs.tolist()
    batch_z = rng.normal(0.0, 0.1, (steps, 100, 3))

    fp = KalmanFilter(dim_x=6, dim_z=3)
    fp.F = np.kron(np.array([[1.0, DT], [0.0, 1.0]]), np.eye(3))
    fp.H = np.eye(3, 6)
    fp.Q = Q_continuous_white_noise(2, DT, 100.0, block_size=3, order_by_dim=False)
    fp.R = np.eye(3) * NOISE**2

    def run_filterpy(n: int) -> None:
        for z in zs[:n]:
            fp.predict()
            fp.update(z)

    lean = LeanTracker([0.0, 0.0, 0.0], process_noise=100.0, measurement_noise=NOISE**2)

    def run_lean(n: int) -> None:
        for z in zlists[:n]:
            lean.predict(DT)
            lean.update(z)

    batch = KinematicKalmanFilter(
        np.zeros((100, 3)), process_noise=100.0, measurement_noise=NOISE**2
    )

    def run_batch(n: int) -> None:
        for z in batch_z[:n]:
            batch.predict(DT)
            batch.update(z)

    des = DoubleExponentialSmoother(np.zeros((100, 3)), alpha=0.3, sample_interval=DT)

    def run_des_batch(n: int) -> None:
        for z in batch_z[:n]:
            des.update(z)

    timings = {"filterpy": [], "lean": [], "batch100": [], "des100": []}
    for r in range(repeats):  # interleave so machine noise hits all alike
        timings["filterpy"].append(per_step_us(run_filterpy, steps, 1))
        timings["lean"].append(per_step_us(run_lean, steps, 1))
        timings["batch100"].append(per_step_us(run_batch, steps, 1) / 100)
        timings["des100"].append(per_step_us(run_des_batch, steps, 1) / 100)
        print(f"  timing round {r + 1}/{repeats}", flush=True)
    return {name: float(np.min(values)) for name, values in timings.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, runs in seconds")
    parser.add_argument("--json", help="write the results as JSON to this path")
    args = parser.parse_args()
    sensors, seconds = (8, 10.0) if args.quick else (60, 60.0)
    steps, repeats = (500, 3) if args.quick else (3000, 7)
    rng = np.random.default_rng(2003)

    motion = human_motion(sensors, seconds, rng)
    now, future = split_now_future(motion)
    measured = now + rng.normal(0.0, NOISE, now.shape)
    half = sensors // 2
    tune_set = (now[:, :half], future[:, :half], measured[:, :half])
    test_set = (now[:, half:], future[:, half:], measured[:, half:])
    settle = int(RATE)  # skip the first second (initial transients)
    print(
        f"{sensors} tracks x {now.shape[0]} samples at 90 Hz, tuned on {half}, scored on the rest"
    )

    hold = errors_mm(test_set[2], test_set[1], settle)
    raw = errors_mm(test_set[2], test_set[0], settle)
    cv = tune(
        "CV KF q", np.logspace(0, 4, 17), lambda m, q: run_kf(m, 2, q), tune_set, test_set, settle
    )
    ca = tune(
        "CA KF q", np.logspace(2, 7, 16), lambda m, q: run_kf(m, 3, q), tune_set, test_set, settle
    )
    seed_cv = tune(
        "CV KF+velocity correction q",
        np.logspace(-2, 4, 13),
        lambda m, q: run_kf(m, 2, q, velocity_correction=True),
        tune_set,
        test_set,
        settle,
    )
    des = tune(
        "DES alpha", np.round(np.linspace(0.05, 0.95, 19), 3), run_des, tune_set, test_set, settle
    )
    ours = min((cv, "cv"), (ca, "ca"), key=lambda item: item[0][2])
    costs = cost(steps, repeats)

    print(f"\n{'method':34s} {'param':>10s} {'filtered mm':>12s} {'50 ms ahead mm':>15s}")
    print(f"{'raw / hold last sample':34s} {'-':>10s} {raw:12.2f} {hold:15.2f}")
    for name, (param, filt, ahead) in [
        ("KF constant velocity", cv),
        ("KF constant acceleration", ca),
        ("KF CV + seed velocity correction", seed_cv),
        ("double exponential smoothing", des),
    ]:
        print(f"{name:34s} {param:10.4g} {filt:12.2f} {ahead:15.2f}")
    print(f"\n{'cost per predict+update':34s} {'us/sensor':>10s}")
    for name, value in costs.items():
        print(f"{name:34s} {value:10.3f}")
    best_kf = ours[0][2]
    best_peer = des[2]
    speed_single = costs["filterpy"] / costs["lean"]
    speed_batch = costs["filterpy"] / costs["batch100"]
    print(f"\nKF ({ours[1]}) 50 ms error / hold = {best_kf / hold:.3f}; vs DES {best_peer:.2f} mm")
    print(f"speed-up vs filterpy: single {speed_single:.1f}x, batched 100 {speed_batch:.0f}x")

    metrics = {
        "raw_error_mm": raw,
        "hold_50ms_error_mm": hold,
        "kf_cv_q": cv[0],
        "kf_cv_filtered_mm": cv[1],
        "kf_cv_50ms_mm": cv[2],
        "kf_ca_q": ca[0],
        "kf_ca_filtered_mm": ca[1],
        "kf_ca_50ms_mm": ca[2],
        "kf_cv_velocity_correction_q": seed_cv[0],
        "kf_cv_velocity_correction_50ms_mm": seed_cv[2],
        "des_alpha": des[0],
        "des_filtered_mm": des[1],
        "des_50ms_mm": des[2],
        "kf_best_50ms_mm": best_kf,
        "kf_50ms_over_hold": best_kf / hold,
        "filterpy_us_per_step": costs["filterpy"],
        "lean_us_per_step": costs["lean"],
        "batch100_us_per_sensor_step": costs["batch100"],
        "des100_us_per_sensor_step": costs["des100"],
        "speedup_single_vs_filterpy": speed_single,
        "speedup_batch100_vs_filterpy": speed_batch,
    }
    targets = {
        "kf_50ms_over_hold": {"value": best_kf / hold, "op": "<=", "target": 0.4},
        "kf_50ms_vs_best_peer_mm": {"value": best_kf, "op": "<=", "target": min(best_peer, hold)},
        "speedup_single_vs_filterpy": {"value": speed_single, "op": ">=", "target": 5.0},
        "speedup_batch100_vs_filterpy": {"value": speed_batch, "op": ">=", "target": 100.0},
    }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"benchmark": "tracking", "metrics": metrics, "targets": targets}, f, indent=2
            )


if __name__ == "__main__":
    main()

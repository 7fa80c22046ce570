#!/usr/bin/env python3
"""Dead-reckoning benchmark: updates sent and error seen by a receiver, three sender policies.

Recorded-style trajectories sampled at 30 Hz (positions, orientations, world velocities and
angular velocities; no accelerations, the publisher estimates those):

* vehicles driving with turns, braking to a stop and pulling away (kinematic model, 300 Hz);
* walking avatars with stops, heading changes and a 3 cm gait bob;
* ballistic and bouncing spheres simulated by ``dve.sim.physics.step`` (120 Hz, restitution 0-0.8);
* spinning objects: a steady tilted spin and a precessing top.

Policies, all with the DIS defaults 1 m / 3 degrees / 5 s heartbeat:

* ``every_tick``: every entity sends every 30 Hz tick;
* ``fpw``: DIS FPW for every entity, publish on threshold crossing or heartbeat;
* ``fpw_pos_only``: the same without the orientation bound (FPW cannot follow rotation at
  all, so this is the kinder reference for its position behaviour);
* ``ours``: start from a per-kind algorithm and let the shadow-model policy
  of ``dve.sim.dead_reckoning.publisher`` switch per entity to the candidate that would
  have lasted longest.

The receiver gets each update in the tick it is sent and extrapolates every entity at each
tick from the last update it has; the error is the distance to the true position at that
tick (plain dead reckoning, as DIS defines the bound), and separately for what a
``RemoteEntityTable`` shows with 0.25 s projective velocity blending.

Usage: ``python bench/bench_dead_reckoning.py [--quick] [--seconds S] [--json PATH]``
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dve.sim import quat
from dve.sim.dead_reckoning.models import DRAlgorithm
from dve.sim.dead_reckoning.publisher import DeadReckoningPublisher
from dve.sim.dead_reckoning.receiver import RemoteEntityTable
from dve.sim.orientation import angle_between
from dve.sim.physics import shapes
from dve.sim.physics.step import step
from dve.sim.physics.world import BodyKind, World
from dve.sim.quat import from_rotation_vector

TICK_HZ = 30
TICK = 1.0 / TICK_HZ


def progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass
class Recording:
    """Truth at every tick: ``(T, N, ...)`` arrays plus a category name per entity."""

    position: np.ndarray
    orientation: np.ndarray
    velocity: np.ndarray
    angular_velocity: np.ndarray
    category: list[str]
    start_algorithm: np.ndarray


def yaw_quat(yaw: np.ndarray) -> np.ndarray:
    z = np.zeros((*yaw.shape, 3))
    z[..., 2] = yaw
    return from_rotation_vector(z)


def _ground_vehicles(rng, n, seconds, *, walkers: bool) -> Recording:
    """Kinematic ground movers under a random schedule of speed and turn-rate targets."""
    sub = 10  # substeps per tick
    h = TICK / sub
    ticks = int(seconds * TICK_HZ)
    pos = np.zeros((n, 3))
    pos[:, :2] = rng.uniform(-50, 50, (n, 2))
    yaw = rng.uniform(-math.pi, math.pi, n)
    speed = np.zeros(n)
    yaw_rate = np.zeros(n)
    target_speed = np.zeros(n)
    target_rate = np.zeros(n)
    next_change = np.zeros(n)
    out = {k: [] for k in ("p", "q", "v", "w")}
    for k in range(ticks * sub):
        t = k * h
        due = t >= next_change
        if due.any():
            m = int(due.sum())
            if walkers:
                walking = rng.random(m) < 0.7
                target_speed[due] = np.where(walking, rng.uniform(1.2, 1.6, m), 0.0)
                target_rate[due] = np.where(walking, rng.uniform(-0.5, 0.5, m), 0.0)
                next_change[due] = t + np.where(
                    walking, rng.uniform(3, 10, m), rng.uniform(1, 3, m)
                )
            else:
                target_speed[due] = rng.choice([0.0, 8.0, 14.0, 20.0], m, p=[0.2, 0.3, 0.3, 0.2])
                target_rate[due] = rng.choice([0.0, 0.0, 0.15, -0.15, 0.3, -0.3], m)
                next_change[due] = t + rng.uniform(3, 8, m)
        if walkers:
            speed += (target_speed - speed) * min(1.0, h / 0.3)
        else:
            dv = np.clip(target_speed - speed, -6.0 * h, 3.0 * h)  # brake 6, accelerate 3 m/s^2
            speed += dv
        rate_goal = np.where(speed > 0.5, target_rate, 0.0)
        yaw_rate += (rate_goal - yaw_rate) * min(1.0, h / 0.5)
        yaw += yaw_rate * h
        heading = np.stack((np.cos(yaw), np.sin(yaw), np.zeros(n)), axis=1)
        vel = heading * speed[:, None]
        pos += vel * h
        if (k + 1) % sub == 0:
            p = pos.copy()
            v = vel.copy()
            if walkers:  # gait bob, 1.8 Hz, 3 cm at walking speed
                amp = 0.03 * speed / 1.4
                phase = 2 * math.pi * 1.8 * t
                p[:, 2] = 1.0 + amp * np.sin(phase)
                v[:, 2] = amp * 2 * math.pi * 1.8 * np.cos(phase)
            out["p"].append(p)
            out["q"].append(yaw_quat(yaw))
            out["v"].append(v)
            w = np.zeros((n, 3))
            w[:, 2] = yaw_rate
            out["w"].append(w)
    name = "avatar" if walkers else "vehicle"
    start = DRAlgorithm.FPW if walkers else DRAlgorithm.RPB
    return Recording(*(np.array(out[k]) for k in "pqvw"), [name] * n, np.full(n, start, np.int8))


def _physics_objects(rng, n, seconds) -> Recording:
    """Spheres thrown over a ground plane, simulated by dve.sim.physics.step at 120 Hz."""
    world = World()
    world.add_body(shapes.plane(), kind=BodyKind.STATIC, restitution=0.8)
    restitution = np.linspace(0.0, 0.8, n)
    for i in range(n):
        world.add_body(
            shapes.sphere(0.15),
            (float(i) * 30.0, 0.0, rng.uniform(1.0, 20.0)),
            restitution=float(restitution[i]),
            linear_velocity=(rng.uniform(-6, 6), rng.uniform(-6, 6), rng.uniform(0, 12)),
            angular_velocity=tuple(rng.uniform(-3, 3, 3)),
        )
    rows = world.rows(world.id[world.kind == BodyKind.DYNAMIC])
    sub = 4
    out = {k: [] for k in "pqvw"}
    ticks = int(seconds * TICK_HZ)
    for k in range(ticks):
        out["p"].append(world.position[rows].copy())
        out["q"].append(world.orientation[rows].copy())
        out["v"].append(world.linear_velocity[rows].copy())
        out["w"].append(world.angular_velocity[rows].copy())
        for _ in range(sub):
            step(world, TICK / sub)
        if k % (5 * TICK_HZ) == 0:
            progress(f"  physics: {k / TICK_HZ:.0f} of {seconds:.0f} s")
    return Recording(
        *(np.array(out[c]) for c in "pqvw"),
        ["ball"] * n,
        np.full(n, DRAlgorithm.RVW, np.int8),
    )


def _spinners(seconds) -> Recording:
    """A steady spin about a tilted axis and a precessing top, both in place."""
    t = np.arange(int(seconds * TICK_HZ)) * TICK
    tilt = from_rotation_vector(np.array([0.35, 0.0, 0.0]))
    spin_rate, precession = 6.0, 0.8
    body_spin = from_rotation_vector(np.outer(t * spin_rate, [0.0, 0.0, 1.0]))
    steady = quat.multiply(np.broadcast_to(tilt, body_spin.shape), body_spin)
    around = from_rotation_vector(np.outer(t * precession, [0.0, 0.0, 1.0]))
    top = quat.multiply(around, steady)
    axis_steady = quat.rotate(tilt, np.array([0.0, 0.0, 1.0]))
    w_steady = np.tile(axis_steady * spin_rate, (len(t), 1))
    w_top = quat.rotate(
        quat.multiply(around, np.broadcast_to(tilt, around.shape)), np.array([0.0, 0.0, 1.0])
    ) * spin_rate + [0.0, 0.0, precession]
    pos = np.zeros((len(t), 2, 3))
    pos[:, 1, 0] = 5.0
    return Recording(
        pos,
        np.stack((steady, top), axis=1),
        np.zeros((len(t), 2, 3)),
        np.stack((w_steady, w_top), axis=1),
        ["spinner"] * 2,
        np.full(2, DRAlgorithm.RPW, np.int8),
    )


def record(seconds: float, seed: int, quick: bool) -> Recording:
    rng = np.random.default_rng(seed)
    n = 2 if quick else 6
    progress("recording trajectories")
    parts = [
        _ground_vehicles(rng, n, seconds, walkers=False),
        _ground_vehicles(rng, n, seconds, walkers=True),
        _physics_objects(rng, max(2, n // 2 + 1), seconds),
        _spinners(seconds),
    ]
    return Recording(
        *(
            np.concatenate([getattr(p, f) for p in parts], axis=1)
            for f in ("position", "orientation", "velocity", "angular_velocity")
        ),
        [c for p in parts for c in p.category],
        np.concatenate([p.start_algorithm for p in parts]),
    )


@dataclass
class Outcome:
    updates: np.ndarray  # per entity
    error: np.ndarray  # (T, N) plain dead reckoning
    smoothed_error: np.ndarray  # (T, N)
    orientation_error: np.ndarray  # (T, N) radians
    seconds_per_tick: float


def run_policy(rec: Recording, publisher: DeadReckoningPublisher) -> Outcome:
    ticks, n = rec.position.shape[:2]
    table = RemoteEntityTable(blend_time=0.25)
    ids = np.arange(n)
    believed = None
    updates = np.zeros(n, np.int64)
    err = np.zeros((ticks, n))
    smooth_err = np.zeros((ticks, n))
    ori_err = np.zeros((ticks, n))
    spent = 0.0
    for k in range(ticks):
        now = k * TICK
        start = time.perf_counter()
        d = publisher.decide(
            now, rec.position[k], rec.orientation[k], rec.velocity[k], rec.angular_velocity[k]
        )
        spent += time.perf_counter() - start
        updates[d.rows] += 1
        if believed is None:
            believed = d.state
        else:
            believed.put(d.rows, d.state)
        table.apply(now, ids[d.rows], d.state)
        p, q = believed.at(now)
        err[k] = np.linalg.norm(p - rec.position[k], axis=1)
        ori_err[k] = angle_between(q, rec.orientation[k])
        sp, _ = table.smoothed(now)
        smooth_err[k, table.ids] = np.linalg.norm(sp - rec.position[k, table.ids], axis=1)
    return Outcome(updates, err, smooth_err, ori_err, spent / ticks)


def policies(rec: Recording) -> dict[str, DeadReckoningPublisher]:
    n = rec.position.shape[1]
    return {
        # heartbeat 0: "due" at every tick, so every entity sends every tick
        "every_tick": DeadReckoningPublisher(n, DRAlgorithm.FPW, adaptive=False, heartbeat=0.0),
        "fpw": DeadReckoningPublisher(n, DRAlgorithm.FPW, adaptive=False),
        # FPW cannot follow any rotation, so with the 3 degree bound every spinning or rolling
        # body sends every tick; this reference drops the orientation bound (ours keeps it)
        "fpw_pos_only": DeadReckoningPublisher(
            n, DRAlgorithm.FPW, adaptive=False, orientation_threshold=np.inf
        ),
        "ours": DeadReckoningPublisher(n, rec.start_algorithm, adaptive=True),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="few entities, 12 s")
    parser.add_argument("--seconds", type=float, default=None, help="recording length")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", type=Path, default=None, help="write the result here")
    args = parser.parse_args()
    seconds = args.seconds or (12.0 if args.quick else 60.0)
    rec = record(seconds, args.seed, args.quick)
    n = rec.position.shape[1]
    cats = np.array(rec.category)
    progress(f"{n} entities, {seconds:.0f} s at {TICK_HZ} Hz")

    outcomes = {}
    for name, pub in policies(rec).items():
        progress(f"running policy {name}")
        outcomes[name] = run_policy(rec, pub)

    metrics: dict[str, float] = {"entities": n, "seconds": seconds}
    print(
        f"\n{'policy':<13}{'category':<9}{'upd/ent/s':>10}{'p50 m':>8}{'p99 m':>8}"
        f"{'max m':>8}{'p99 sm':>8}{'max sm':>8}{'p99 deg':>8}"
    )
    for name, o in outcomes.items():
        for cat in ["all", *dict.fromkeys(rec.category)]:
            cols = np.ones(n, bool) if cat == "all" else cats == cat
            rate = o.updates[cols].sum() / cols.sum() / seconds
            e, s, r = (
                o.error[:, cols],
                o.smoothed_error[:, cols],
                np.degrees(o.orientation_error[:, cols]),
            )
            row = {
                "updates_per_entity_s": rate,
                "p50_error_m": float(np.percentile(e, 50)),
                "p99_error_m": float(np.percentile(e, 99)),
                "max_error_m": float(e.max()),
                "p99_smoothed_error_m": float(np.percentile(s, 99)),
                "max_smoothed_error_m": float(s.max()),
                "p99_orientation_error_deg": float(np.percentile(r, 99)),
            }
            print(
                f"{name:<13}{cat:<9}{rate:>10.3f}{row['p50_error_m']:>8.3f}"
                f"{row['p99_error_m']:>8.3f}{row['max_error_m']:>8.3f}"
                f"{row['p99_smoothed_error_m']:>8.3f}{row['max_smoothed_error_m']:>8.3f}"
                f"{row['p99_orientation_error_deg']:>8.2f}"
            )
            prefix = name if cat == "all" else f"{name}_{cat}"
            metrics.update({f"{prefix}_{k}": v for k, v in row.items()})
        metrics[f"{name}_decide_ms_per_tick"] = o.seconds_per_tick * 1e3

    every = outcomes["every_tick"].updates.sum()
    fewer_vs_every = 1.0 - outcomes["ours"].updates.sum() / every
    ratio = outcomes["ours"].updates.sum() / outcomes["fpw"].updates.sum()
    not_spin = cats != "spinner"
    ratio_no_spin = (
        outcomes["ours"].updates[not_spin].sum() / outcomes["fpw"].updates[not_spin].sum()
    )
    metrics["ours_fewer_updates_than_every_tick"] = fewer_vs_every
    metrics["fpw_fewer_updates_than_every_tick"] = 1.0 - outcomes["fpw"].updates.sum() / every
    metrics["updates_ratio_ours_over_fpw"] = ratio
    metrics["updates_ratio_ours_over_fpw_without_spinners"] = ratio_no_spin
    ratio_pos_only = outcomes["ours"].updates.sum() / outcomes["fpw_pos_only"].updates.sum()
    metrics["updates_ratio_ours_over_fpw_pos_only"] = ratio_pos_only
    print(
        f"\nours: {100 * fewer_vs_every:.1f} % fewer updates than every tick; "
        f"ours/FPW = {ratio:.3f} (without spinners {ratio_no_spin:.3f}, "
        f"vs FPW without orientation bound {ratio_pos_only:.3f}); "
        f"p99 error ours {metrics['ours_p99_error_m']:.3f} m, "
        f"FPW {metrics['fpw_p99_error_m']:.3f} m"
    )
    result = {
        "benchmark": "dead_reckoning",
        "metrics": metrics,
        "targets": {
            "ours_fewer_updates_than_every_tick": {
                "value": fewer_vs_every,
                "op": ">=",
                "target": 0.95,
            },
            "ours_p99_error_m": {"value": metrics["ours_p99_error_m"], "op": "<=", "target": 1.0},
            "updates_ratio_ours_over_fpw": {"value": ratio, "op": "<=", "target": 1.0},
        },
    }
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        progress(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Haptic force model benchmark: cost of one 1 kHz servo tick against a 10,000-triangle mesh.

Measures, in one run:

(a) SDF build: ``build_signed_distance_grid`` of a torus mesh (10,000 triangles, 5 cm major
    and 1.5 cm minor radius, 1 mm voxels), its time and its error against trimesh's exact
    signed distance on random points near the surface;
(b) one tool: ``HapticRenderer.step_tool`` per tick on a scripted 1 kHz path that dips in
    and out of the tube while sliding around it (free flight, first contact, sliding with
    friction, release), µs per evaluation p50/p99, and how far the proxy strays from the
    surface (|phi(proxy)|, p99 over contact ticks);
    Then, untimed and without friction or damping, |F| against k times the exact depth
    from trimesh, and the largest force change between two ticks in contact;
(c) five tools (a hand's fingertips) on phase-shifted paths, µs per ``step`` call;
(d) the peer: ``trimesh.proximity.signed_distance`` on the same mesh, µs per point in one
    batch call and per single-point call (what a servo loop would pay per query), and
    numpy-batched ``SignedDistanceGrid.sample`` on one point against ``sample_one``.

The machine is shared: every tick is timed on the thread's CPU clock (the cost of the
evaluation, without the milliseconds another process may hold the core) and on the wall
clock; every timing runs in ``--repeats`` rounds and the headline is the least disturbed
round (lowest CPU p99), as ``timeit`` recommends; the median p99 over rounds and the wall
figures are in the JSON too. The garbage collector is paused inside timed phases.

Usage: ``python bench/bench_haptics.py [--quick] [--repeats R] [--json PATH]``
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh

from dve.sim.haptics.device import DEVICES, Material
from dve.sim.haptics.rendering import HapticBody, HapticRenderer
from dve.sim.haptics.sdf import SignedDistanceGrid, build_signed_distance_grid

MAJOR, MINOR = 0.05, 0.015
SERVO_PERIOD_US = 1000.0
START_LIFT = np.array([0.0, 0.0, 0.01])  # tools start 1 cm above their path, in free space


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def tool_path(ticks: int, phase: float) -> tuple[np.ndarray, np.ndarray]:
    """1 kHz path over the torus top: circles at 3 cm/s, wobbles across the tube, dips 4 mm."""
    t = np.arange(ticks) / 1000.0
    angle = 0.6 * t + phase
    radius = MAJOR + 0.006 * np.sin(2 * np.pi * 0.7 * t + phase)
    height = MINOR + 0.003 - 0.007 * (0.5 + 0.5 * np.sin(2 * np.pi * 1.5 * t + 2 * phase))
    pos = np.column_stack((radius * np.cos(angle), radius * np.sin(angle), height))
    return pos, np.gradient(pos, axis=0) * 1000.0


def time_ticks(fn: Callable[[int], object], ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """Wall-clock and thread-CPU microseconds of each call ``fn(k)``, GC paused.

    The CPU clock leaves out the time other processes hold the core (this machine is shared
    and preempts us for milliseconds); the wall clock is what a servo loop would see here.
    """
    wall, cpu = np.empty(ticks), np.empty(ticks)
    wall_clock, cpu_clock = time.perf_counter_ns, time.thread_time_ns
    gc.disable()
    try:
        for k in range(ticks):
            c0, w0 = cpu_clock(), wall_clock()
            fn(k)
            w1, c1 = wall_clock(), cpu_clock()
            wall[k], cpu[k] = w1 - w0, c1 - c0
    finally:
        gc.enable()
    return wall / 1000.0, cpu / 1000.0


def best_round(rounds: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
    """p50/p99 of the least disturbed round (lowest CPU p99), both clocks, and the median."""
    p99s = [float(np.quantile(cpu, 0.99)) for _, cpu in rounds]
    wall, cpu = rounds[int(np.argmin(p99s))]
    return {"p50": float(np.quantile(cpu, 0.5)), "p99": float(np.quantile(cpu, 0.99)),
            "max": float(cpu.max()), "median_round_p99": statistics.median(p99s),
            "wall_p50": float(np.quantile(wall, 0.5)),
            "wall_p99": float(np.quantile(wall, 0.99))}


def run_tools(grid: SignedDistanceGrid, n_tools: int, ticks: int,
              repeats: int) -> tuple[dict[str, float], float]:
    material = Material(stiffness=1000.0, damping=1.0, friction=0.3, friction_depth=50.0)
    paths = [tool_path(ticks, 2 * np.pi * i / n_tools) for i in range(n_tools)]
    pos = np.stack([p for p, _ in paths], axis=1)  # (ticks, tools, 3)
    vel = np.stack([v for _, v in paths], axis=1)
    samples, contact = [], 0.0
    for _ in range(repeats):
        renderer = HapticRenderer([HapticBody(grid, material)], DEVICES["falcon"],
                                  n_tools=n_tools)
        renderer.reset(pos[0] + START_LIFT)
        touching = np.zeros(ticks, dtype=bool)
        off_surface = []
        if n_tools == 1:
            plist, vlist = pos[:, 0].tolist(), vel[:, 0].tolist()

            def tick(k: int, r: HapticRenderer = renderer, p: list = plist,
                     v: list = vlist) -> None:
                r.step_tool(0, *p[k], *v[k])
        else:
            def tick(k: int, r: HapticRenderer = renderer) -> None:
                r.step(pos[k], vel[k])
        samples.append(time_ticks(tick, ticks))
        # contact share from an untimed replay (the renderer is deterministic)
        renderer.reset(pos[0] + START_LIFT)
        for k in range(ticks):
            renderer.step(pos[k], vel[k])
            touching[k] = renderer.contact_body[0] >= 0
            if touching[k]:
                off_surface.append(abs(grid.potential_one(*renderer.proxies[0])))
        contact = float(touching.mean())
    stats = best_round(samples)
    stats["proxy_off_surface_p99_um"] = float(np.quantile(off_surface, 0.99)) * 1e6
    return stats, contact


def force_accuracy(mesh: trimesh.Trimesh, grid: SignedDistanceGrid,
                   ticks: int) -> dict[str, float]:
    """Frictionless, undamped replay: |F| against k·(exact depth), and the largest tick jump."""
    k = 1000.0
    renderer = HapticRenderer([HapticBody(grid, Material(stiffness=k, damping=0.0))],
                              DEVICES["falcon"])
    pos, _ = tool_path(ticks, 0.0)
    renderer.reset(pos[:1] + START_LIFT)
    forces, touching = np.empty((ticks, 3)), np.zeros(ticks, dtype=bool)
    for t in range(ticks):
        forces[t] = renderer.step(pos[t:t + 1], np.zeros((1, 3)))[0]
        touching[t] = renderer.contact_body[0] >= 0
    pick = np.flatnonzero(touching)[::10]
    depth = trimesh.proximity.signed_distance(mesh, pos[pick])  # trimesh: positive inside
    inside = depth > 0.0
    err = np.abs(np.linalg.norm(forces[pick], axis=1) - k * depth)[inside]
    steady = touching[1:] & touching[:-1]
    jumps = np.linalg.norm(np.diff(forces, axis=0), axis=1)[steady]
    return {"median_mN": float(np.median(err)) * 1e3, "max_mN": float(err.max()) * 1e3,
            "max_jump_mN": float(jumps.max()) * 1e3}


def peer_trimesh(mesh: trimesh.Trimesh, points: np.ndarray) -> tuple[float, float]:
    """trimesh signed distance: µs per point in a batch call (best of 3) and per 1-point call."""
    batch = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        trimesh.proximity.signed_distance(mesh, points)
        batch = min(batch, (time.perf_counter() - t0) / points.shape[0] * 1e6)
    _, single = time_ticks(lambda k: trimesh.proximity.signed_distance(mesh, points[k:k + 1]),
                           min(200, points.shape[0]))
    return batch, float(np.median(single))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small mesh and few ticks")
    ap.add_argument("--repeats", type=int, default=None, help="timing rounds")
    ap.add_argument("--json", type=Path, help="write the results as JSON here")
    args = ap.parse_args()
    sections = (40, 20) if args.quick else (100, 50)
    spacing = 0.002 if args.quick else 0.001
    ticks = 1000 if args.quick else 5000
    repeats = args.repeats or (2 if args.quick else 5)

    mesh = trimesh.creation.torus(MAJOR, MINOR, major_sections=sections[0],
                                  minor_sections=sections[1])
    _progress(f"building SDF of {len(mesh.faces)} triangles at {spacing * 1000:.0f} mm ...")
    t0 = time.perf_counter()
    grid = build_signed_distance_grid(mesh, spacing)
    build_s = time.perf_counter() - t0

    rng = np.random.default_rng(7)
    near = np.asarray(mesh.sample(2000, seed=7)) + rng.uniform(-0.01, 0.01, (2000, 3))
    near = near[np.all((near >= grid.origin) & (near <= grid.upper), axis=1)]  # in the grid
    _progress("trimesh exact signed distance (peer) ...")
    exact = -trimesh.proximity.signed_distance(mesh, near)  # trimesh: positive inside
    error = np.abs(grid.sample(near)[0] - exact)
    peer_batch_us, peer_single_us = peer_trimesh(mesh, near[:500])

    _progress(f"one tool, {ticks} ticks x {repeats} rounds ...")
    one, contact_one = run_tools(grid, 1, ticks, repeats)
    _progress(f"five tools, {ticks} ticks x {repeats} rounds ...")
    five, contact_five = run_tools(grid, 5, ticks, repeats)

    _progress("force accuracy against trimesh depth ...")
    accuracy = force_accuracy(mesh, grid, ticks)
    p = near[:1]
    numpy_one = float(np.median(time_ticks(lambda k: grid.sample(p), 2000)[1]))
    x, y, z = p[0].tolist()
    scalar_one = float(np.median(time_ticks(lambda k: grid.sample_one(x, y, z), 2000)[1]))

    metrics = {
        "triangles": float(len(mesh.faces)),
        "grid_nodes": float(np.prod(grid.shape)),
        "voxel_mm": spacing * 1000.0,
        "sdf_build_s": build_s,
        "sdf_max_error_voxels": float(error.max() / spacing),
        "sdf_median_error_voxels": float(np.median(error) / spacing),
        "single_tool_p50_us": one["p50"],
        "single_tool_p99_us": one["p99"],
        "single_tool_max_us": one["max"],
        "single_tool_median_round_p99_us": one["median_round_p99"],
        "single_tool_wall_p50_us": one["wall_p50"],
        "single_tool_wall_p99_us": one["wall_p99"],
        "single_tool_contact_fraction": contact_one,
        "proxy_off_surface_p99_um": one["proxy_off_surface_p99_um"],
        "force_vs_exact_depth_error_median_mN": accuracy["median_mN"],
        "force_vs_exact_depth_error_max_mN": accuracy["max_mN"],
        "force_max_jump_per_tick_in_contact_mN": accuracy["max_jump_mN"],
        "servo_period_free_fraction": 1.0 - one["p99"] / SERVO_PERIOD_US,
        "five_tools_p50_us_per_tick": five["p50"],
        "five_tools_p99_us_per_tick": five["p99"],
        "five_tools_median_round_p99_us_per_tick": five["median_round_p99"],
        "five_tools_wall_p50_us_per_tick": five["wall_p50"],
        "five_tools_wall_p99_us_per_tick": five["wall_p99"],
        "five_tools_p99_us_per_tool": five["p99"] / 5.0,
        "five_tools_contact_fraction_tool0": contact_five,
        "five_tools_servo_period_free_fraction": 1.0 - five["p99"] / SERVO_PERIOD_US,
        "trimesh_signed_distance_us_per_point_batch": peer_batch_us,
        "trimesh_signed_distance_us_per_single_call": peer_single_us,
        "speedup_vs_trimesh_batch_point_p50": peer_batch_us / one["p50"],
        "speedup_vs_trimesh_single_call_p50": peer_single_us / one["p50"],
        "grid_sample_numpy_one_point_us": numpy_one,
        "grid_sample_one_scalar_us": scalar_one,
    }
    targets = {
        "single_tool_p99_us": {"value": one["p99"], "op": "<=", "target": 50.0},
        "servo_period_free_fraction": {"value": metrics["servo_period_free_fraction"],
                                       "op": ">=", "target": 0.9},
        "five_tools_servo_period_free_fraction": {
            "value": metrics["five_tools_servo_period_free_fraction"], "op": ">=",
            "target": 0.9},
        "sdf_max_error_voxels": {"value": metrics["sdf_max_error_voxels"], "op": "<=",
                                 "target": 1.0},
    }
    print(f"{'metric':48s} value")
    for name, value in metrics.items():
        print(f"{name:48s} {value:12.3f}")
    print("\ntargets")
    for name, t in targets.items():
        ok = t["value"] <= t["target"] if t["op"] == "<=" else t["value"] >= t["target"]
        print(f"{name:48s} {t['value']:10.3f} {t['op']} {t['target']:<8} "
              f"{'ok' if ok else 'MISSED'}")
    if args.json:
        args.json.write_text(json.dumps({"benchmark": "haptics", "metrics": metrics,
                                         "targets": targets}, indent=2))


if __name__ == "__main__":
    main()

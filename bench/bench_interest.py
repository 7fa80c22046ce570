#!/usr/bin/env python3
"""Interest management benchmark: InterestManager against the brute-force oracle, same run.

Scenarios: an open 1 km² field with 1,000 and 10,000 moving entities; a dense building (10×10
rooms with doorways, walls opaque) with 1,024 entities; a crowd that walks into one grid cell
(with a per-client byte budget). Every subscriber is an avatar entity. Per scenario:

* recall / precision of the manager's relevant pairs against the oracle's perceivable pairs,
  delivery recall (oracle pairs that got an update within their max interval) and precision of
  the updates actually sent (fraction going to a pair the oracle marks perceivable);
* messages and bytes per client per second (144-byte Entity State PDUs) after rate LOD and
  budget, against broadcast-to-all, and what a client receives from its joined multicast groups;
* multicast groups in use, group joins + leaves per client per second (after the first tick);
* messages per client per second if every relevant pair were sent every tick (what culling
  alone gives, before rate LOD), to show how much of the reduction each part earns;
* matching time per tick (InterestManager.update; median and best wall time, and the median
  CPU time of the thread) against the oracle in the same run. The machine is shared: the wall
  median is the target figure; the best and the CPU time show the cost without other
  processes taking the CPU.

The manager runs with its defaults (dynamic grid on: crowded cells split into sub-cell groups).

Usage: ``python bench/bench_interest.py [--quick] [--json PATH]``
"""

from __future__ import annotations

import argparse
import gc
import json
import statistics
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from dve.interest_mgmt.awareness import AwarenessProfile
from dve.interest_mgmt.budget import RateLod, UpdateScheduler
from dve.interest_mgmt.building import Building
from dve.interest_mgmt.csr import Csr
from dve.interest_mgmt.grid import GridSpec
from dve.interest_mgmt.manager import InterestConfig, InterestManager

from interest_oracle import AwarenessOracle
from office_grid import grid_building

RATE_HZ = 30.0
ESPDU_BYTES = 144
MAX_INTERVAL = 30  # ticks: nothing relevant waits longer than 1 s
# radii per medium (visual, audio, text, haptic): aura, focus, nimbus; 120° field of view
AURA, FOCUS, NIMBUS, HALF_FOV = (1.0, 3.0, 5.0, 0.5), (40.0, 20.0, 25.0, 1.5), \
    (40.0, 15.0, 25.0, 1.0), 60.0


@dataclass
class Scenario:
    name: str
    n: int
    n_subs: int
    ticks: int
    oracle_every: int
    building: Building | None
    lo: np.ndarray
    hi: np.ndarray
    gather_to: np.ndarray | None = None
    budget_updates_per_tick: int | None = None


def _pairs(csr: Csr, n: int) -> np.ndarray:
    return np.sort(csr.row_ids() * n + csr.indices)


def _walk(rng: np.random.Generator, pos: np.ndarray, vel: np.ndarray, sc: Scenario) -> None:
    dt = 1.0 / RATE_HZ
    if sc.gather_to is not None:
        to = sc.gather_to - pos
        vel[:] = 1.4 * to / np.maximum(np.linalg.norm(to, axis=1), 1e-6)[:, None]
        vel[np.linalg.norm(to, axis=1) < 2.0] = 0.0
    else:
        vel += rng.normal(0.0, 0.3, vel.shape) * dt
        vel[:, 2] = 0.0
    pos += vel * dt
    np.clip(pos, sc.lo, sc.hi, out=pos)


def _initial(rng: np.random.Generator, sc: Scenario) -> tuple[np.ndarray, ...]:
    pos = rng.uniform(sc.lo, sc.hi, (sc.n, 3))
    if sc.building is not None:  # everyone starts inside a room, away from the walls
        room = rng.integers(0, sc.building.n_rooms, sc.n)
        u = rng.uniform(0.05, 0.95, (sc.n, 3))
        lo, hi = sc.building.room_lo[room], sc.building.room_hi[room]
        pos = lo + u * (hi - lo)
        pos[:, 2] = 1.7
    yaw = rng.uniform(0, 2 * np.pi, sc.n)
    q = np.column_stack([np.zeros(sc.n), np.zeros(sc.n), np.sin(yaw / 2), np.cos(yaw / 2)])
    vel = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros(sc.n)]) * 1.4
    return pos, q, vel


def run(sc: Scenario, seed: int = 0) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    pos, q, vel = _initial(rng, sc)
    profile = AwarenessProfile.uniform(sc.n, AURA, FOCUS, NIMBUS, HALF_FOV)
    subs = rng.choice(sc.n, sc.n_subs, replace=False)
    cfg = InterestConfig(grid=GridSpec(max(FOCUS) / 2))
    manager = InterestManager(cfg, sc.building, subs)
    oracle = AwarenessOracle(sc.building, cfg.audio_hops)
    budget = (None if sc.budget_updates_per_tick is None
              else sc.budget_updates_per_tick * ESPDU_BYTES)
    sched = UpdateScheduler(sc.n, RateLod(0.5, 4), np.full(sc.n, MAX_INTERVAL), ESPDU_BYTES,
                            budget)
    t_match, t_oracle, cpu_match = [], [], []
    sent_total = sent_true = relevant_total = 0
    recall_hits = recall_all = prec_hits = prec_all = deliv_hits = 0
    group_changes = 0
    mcast_msgs = 0.0
    groups_used = []
    for tick in range(sc.ticks):
        _walk(rng, pos, vel, sc)
        gc.disable()
        t0, c0 = time.perf_counter(), time.thread_time()
        res = manager.update(pos, q, profile)
        t_match.append(time.perf_counter() - t0)
        cpu_match.append(time.thread_time() - c0)
        gc.enable()
        send = sched.schedule(tick, res.relevant)
        relevant_total += len(res.relevant.indices)
        sent_total += int(send.sum())
        if tick > 0:
            group_changes += len(res.changes.joins.indices) + len(res.changes.leaves.indices)
        joined = manager.membership.joined()
        publishers = np.bincount(res.publish_group, minlength=manager.membership.n_groups)
        mcast_msgs += publishers[joined.indices].sum() - len(subs)  # minus one's own updates
        groups_used.append(len(np.unique(res.publish_group)))
        if tick % sc.oracle_every == 0:
            t0 = time.perf_counter()
            truth, _ = oracle.compute(pos, q, profile, subs)
            t_oracle.append(time.perf_counter() - t0)
            want, got = _pairs(truth, sc.n), _pairs(res.relevant, sc.n)
            recall_hits += int(np.isin(want, got).sum())
            recall_all += len(want)
            prec_hits += int(np.isin(got, want).sum())
            prec_all += len(got)
            last = sched.last_sent_of(truth.row_ids(), truth.indices)
            deliv_hits += int((tick - last < MAX_INTERVAL).sum())
            sent_keys = (res.relevant.row_ids() * sc.n + res.relevant.indices)[send]
            sent_true += int(np.isin(sent_keys, want).sum())
        print(f"  {sc.name}: tick {tick + 1}/{sc.ticks}", end="\r", file=sys.stderr)
    print(file=sys.stderr)
    seconds = sc.ticks / RATE_HZ
    oracle_ticks = len(t_oracle)
    msgs = sent_total / len(subs) / seconds
    broadcast = (sc.n - 1) * RATE_HZ
    steady = t_match[1:] if len(t_match) > 1 else t_match  # tick 0 joins everything
    match_ms = statistics.median(steady) * 1e3
    oracle_ms = statistics.median(t_oracle) * 1e3
    return {
        "recall": recall_hits / max(recall_all, 1),
        "precision": prec_hits / max(prec_all, 1),
        "delivery_recall": deliv_hits / max(recall_all, 1),
        "oracle_pairs_per_sub": recall_all / oracle_ticks / len(subs),
        "msgs_per_client_s": msgs,
        "bytes_per_client_s": msgs * ESPDU_BYTES,
        "broadcast_msgs_per_client_s": broadcast,
        "msg_reduction_x": broadcast / max(msgs, 1e-9),
        "culled_full_rate_msgs_per_client_s": relevant_total / len(subs) / seconds,
        "culled_full_rate_reduction_x": broadcast / max(relevant_total / len(subs) / seconds,
                                                       1e-9),
        "multicast_msgs_per_client_s": mcast_msgs / len(subs) / seconds,
        "groups_in_use": float(np.mean(groups_used)),
        "joins_leaves_per_client_s": group_changes / len(subs) / max(seconds - 1 / RATE_HZ, 1e-9),
        "match_ms": match_ms,
        "match_best_ms": min(steady) * 1e3,
        "match_cpu_ms": statistics.median(cpu_match[1:] if len(cpu_match) > 1 else cpu_match)
        * 1e3,
        "oracle_ms": oracle_ms,
        "oracle_best_ms": min(t_oracle) * 1e3,
        "speedup_x": oracle_ms / match_ms,
        "budget_overruns": float(sched.overrun_ticks),
    }


def scenarios(quick: bool) -> list[Scenario]:
    field_lo, field_hi = np.array([0.0, 0.0, 1.7]), np.array([1000.0, 1000.0, 1.7])
    side = 6 if quick else 10
    building = grid_building(side, side, seed=5)
    b_hi = building.room_hi.max(axis=0)
    t = 6 if quick else 20
    small = 300 if quick else 1000
    big = 2000 if quick else 10_000
    subs = 300 if quick else 1000
    crowd_at = np.array([[512.0, 512.0, 1.7]])
    return [
        Scenario(f"field_{small}", small, min(small, subs), t, 2, None, field_lo, field_hi),
        Scenario(f"field_{big}", big, subs, t, 5, None, field_lo, field_hi),
        Scenario("building", 256 if quick else 1024, 256 if quick else 1024, t, 5, building,
                 np.array([0.0, 0.0, 1.7]), np.array([b_hi[0], b_hi[1], 1.7])),
        Scenario("crowd", small, min(small, subs), 3 * t, 10, None,
                 np.array([480.0, 480.0, 1.7]), np.array([545.0, 545.0, 1.7]), crowd_at, 32),
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", type=str, default=None)
    args = ap.parse_args(argv)
    results: dict[str, dict[str, float]] = {}
    for sc in scenarios(args.quick):
        print(f"{sc.name}: {sc.n} entities, {sc.n_subs} subscribers, {sc.ticks} ticks",
              file=sys.stderr)
        results[sc.name] = run(sc)
    cols = {"recall": "recall", "precision": "precision", "delivery_recall": "deliv.recall",
            "msgs_per_client_s": "msgs/cl/s", "bytes_per_client_s": "bytes/cl/s",
            "broadcast_msgs_per_client_s": "bcast msgs/s", "msg_reduction_x": "reduction x",
            "culled_full_rate_reduction_x": "cull-only x",
            "multicast_msgs_per_client_s": "mcast msgs/s", "groups_in_use": "groups",
            "joins_leaves_per_client_s": "join+leave/s", "match_ms": "match ms",
            "match_best_ms": "match best", "match_cpu_ms": "match cpu",
            "oracle_ms": "oracle ms", "speedup_x": "speedup x"}
    print(f"{'scenario':<12}" + "".join(f"{c:>13}" for c in cols.values()))
    for name, r in results.items():
        print(f"{name:<12}" + "".join(f"{r[c]:>13.3f}" for c in cols))
    metrics: dict[str, Any] = {f"{s}.{k}": v for s, r in results.items() for k, v in r.items()}
    big = [s for s in results if s.startswith("field_")][-1]
    min_recall = min(r["recall"] for r in results.values())
    min_delivery = min(r["delivery_recall"] for r in results.values())
    targets = {
        "recall": {"value": min_recall, "op": ">=", "target": 1.0},
        "delivery_recall": {"value": min_delivery, "op": ">=", "target": 1.0},
        "building_msg_reduction_x": {"value": results["building"]["msg_reduction_x"],
                                     "op": ">=", "target": 40.0},
        f"{big}_match_ms": {"value": results[big]["match_ms"], "op": "<=", "target": 5.0},
        f"{big}_speedup_vs_oracle_x": {"value": results[big]["speedup_x"], "op": ">=",
                                       "target": 20.0},
    }
    for name, t in targets.items():
        ok = t["value"] >= t["target"] if t["op"] == ">=" else t["value"] <= t["target"]
        print(f"target {name}: {t['value']:.3f} {t['op']} {t['target']}  "
              f"{'met' if ok else 'NOT met'}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"benchmark": "interest", "metrics": metrics, "targets": targets}, fh,
                      indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The idle server: the default world with no clients, as ``dve server`` runs it.

Two measurements of whole :func:`dve.server.pipeline.run_tick` calls (physics, dead reckoning,
interest management, encoding; no sockets, there is nobody to send to):

* ``idle``: the first minute after the world is loaded (skipping the first second, whose
  ticks publish every entity once), what ``dve status`` shows someone who started
  ``dve server`` and looks a minute later: the balls roll off the ramp and come to rest,
  the crates sleep from the start. ``settling`` is the part of it while any dynamic body
  was awake (no target: its cost is that of the bodies moving);
* ``asleep``: the world stepped on until every dynamic body sleeps (bounded by
  ``SETTLE_LIMIT_S`` simulated seconds), then ticks of the resting world.

A tick of a world where little happens should cost little: these are the floor every
server pays, whatever its clients do. Used by ``bench_server.py``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from dve.server.app import Server, load_server_world
from dve.server.config import ServerSettings
from dve.server.pipeline import run_tick
from dve.sim import BodyKind

TICK_HZ = 60.0
WARMUP_TICKS = 60  # the first second publishes every entity (creation) and drops bodies
IDLE_WINDOW_S = 60.0
SETTLE_LIMIT_S = 120.0  # simulated seconds within which every dynamic body must sleep
#: Targets of issue #16: an idle server's tick, and a resting world's.
IDLE_P50_MS, IDLE_P99_MS, ASLEEP_P50_MS = 1.5, 4.0, 0.5


@dataclass
class IdleResult:
    idle_p50_ms: float
    idle_p99_ms: float
    settling_p50_ms: float  # the idle ticks while some dynamic body was awake (nan: none)
    asleep_p50_ms: float
    asleep_p99_ms: float
    settled_after_s: float  # simulated seconds until every dynamic body slept (inf: never)


def idle_server() -> Server:
    """A server on the default world, no clients."""
    loaded, world_hash = load_server_world(None)
    return Server(ServerSettings(tick_hz=TICK_HZ), loaded, world_hash)


def all_asleep(server: Server) -> bool:
    w = server.world
    return not bool(np.any((w.kind == BodyKind.DYNAMIC) & w.awake))


def timed_ticks(server: Server, ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """Seconds each of ``ticks`` calls of ``run_tick(server)`` took, and whether some dynamic
    body was awake after it."""
    out, awake = np.empty(ticks), np.empty(ticks, bool)
    for k in range(ticks):
        started = time.perf_counter()
        run_tick(server)
        out[k] = time.perf_counter() - started
        awake[k] = not all_asleep(server)
    return out, awake


def settle(server: Server, limit_s: float = SETTLE_LIMIT_S) -> float:
    """Tick until every dynamic body sleeps; the simulated time that took (inf: not within
    ``limit_s``)."""
    for _ in range(int(limit_s * TICK_HZ)):
        if all_asleep(server):
            return server.world.time
        run_tick(server)
    return server.world.time if all_asleep(server) else float("inf")


def measure_idle(asleep_ticks: int) -> IdleResult:
    """The idle minute, then ``asleep_ticks`` ticks of the resting world."""
    server = idle_server()
    timed_ticks(server, WARMUP_TICKS)
    idle, awake = timed_ticks(server, int(IDLE_WINDOW_S * TICK_HZ))
    idle *= 1e3
    settling = float(np.percentile(idle[awake], 50)) if awake.any() else float("nan")
    if awake[-1]:
        settled = settle(server)
    else:  # asleep since the tick after the last one that left a body awake
        awake_ticks = np.flatnonzero(awake)
        first_asleep = awake_ticks[-1] + 1 if awake_ticks.size else -1
        settled = (WARMUP_TICKS + first_asleep + 1) / TICK_HZ
    asleep = timed_ticks(server, asleep_ticks)[0] * 1e3
    return IdleResult(float(np.percentile(idle, 50)), float(np.percentile(idle, 99)),
                      settling, float(np.percentile(asleep, 50)),
                      float(np.percentile(asleep, 99)), settled)


def idle_metrics(r: IdleResult) -> tuple[dict[str, float], dict[str, dict]]:
    """Metrics and targets in the benchmarks' JSON convention."""
    metrics = {"idle_tick_p50_ms": r.idle_p50_ms, "idle_tick_p99_ms": r.idle_p99_ms,
               "asleep_tick_p50_ms": r.asleep_p50_ms, "asleep_tick_p99_ms": r.asleep_p99_ms,
               # -1: not every dynamic body slept within SETTLE_LIMIT_S
               "idle_settled_after_s": (r.settled_after_s if np.isfinite(r.settled_after_s)
                                        else -1.0)}
    if np.isfinite(r.settling_p50_ms):  # (no tick had a body awake: nothing to report)
        metrics["idle_settling_tick_p50_ms"] = r.settling_p50_ms
    targets = {name: {"value": metrics[name], "op": "<=", "target": goal}
               for name, goal in (("idle_tick_p50_ms", IDLE_P50_MS),
                                  ("idle_tick_p99_ms", IDLE_P99_MS),
                                  ("asleep_tick_p50_ms", ASLEEP_P50_MS))}
    return metrics, targets


def describe(r: IdleResult) -> str:
    settled = (f"every dynamic body asleep after {r.settled_after_s:.1f} s"
               if np.isfinite(r.settled_after_s)
               else f"NOT every dynamic body asleep within {SETTLE_LIMIT_S:.0f} s")
    return (f"idle default world, no clients, first {IDLE_WINDOW_S:.0f} s: tick p50 "
            f"{r.idle_p50_ms:.2f} ms (target <= {IDLE_P50_MS}), p99 {r.idle_p99_ms:.2f} ms "
            f"(<= {IDLE_P99_MS}), p50 while bodies settle {r.settling_p50_ms:.2f} ms; "
            f"{settled}: p50 {r.asleep_p50_ms:.2f} ms (<= {ASLEEP_P50_MS}), "
            f"p99 {r.asleep_p99_ms:.2f} ms")

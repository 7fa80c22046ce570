"""Server tick cost: 1,000 and 10,000 dynamic entities at 60 Hz with 0 and 100 subscribers.

Each case builds an in-process :class:`dve.server.app.Server` over a world of moving spheres
(zero gravity, so they keep moving; 2 % get a random velocity kick every tick, so dead
reckoning has real work, with the server's default adaptive algorithm choice on), adds the
subscribers as joined relay clients (their avatars are interest-management subscribers and
get their relevant entities by unicast), and times whole ticks through the daemon's own
entry point, :func:`dve.server.pipeline.run_tick`: intents, physics, collision events, the
dead-reckoning publisher, interest management, batch encoding, bundling — and the sends,
through a real UDP socket to a local sink. Physics time is the pipeline's ``step`` stage.

Peer in the same run: the same pipeline publishing every entity every tick (no dead
reckoning, the "send everything" baseline of game netcode): the PDU ratio is what dead
reckoning saves, the time ratio what it costs.

The idle server (the default world with no clients, while it settles and once every
dynamic body sleeps) is measured too: see ``server_idle.py``; and the same world with one
haptic client pushing the crate against it, tick by tick in turn: see ``server_haptic.py``.

``--backend`` picks the physics backend of the moving-sphere cases as ``dve server``'s
``physics_backend`` does (per world size, for ``auto``); the idle and haptic parts stay
on numpy, the reference.

    python bench/bench_server.py [--quick] [--json PATH] [--backend numpy|opencl|auto]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import socket
import sys
import time
from dataclasses import dataclass

import numpy as np
from server_haptic import describe as describe_haptic
from server_haptic import haptic_metrics, measure_haptic
from server_idle import describe, idle_metrics, measure_idle

from dve.server.app import Server
from dve.server.config import ServerSettings
from dve.server.outbound import Outbox
from dve.server.pipeline import run_tick
from dve.sim import LoadedWorld, World, sphere
from dve.sim.physics.backend import choose_backend

TICK_HZ = 60.0
BUDGET_MS = 1000.0 / TICK_HZ
SPACING_M = 8.0  # mean distance between neighbours
KICK_FRACTION = 0.02


@dataclass
class CaseResult:
    entities: int
    subscribers: int
    tick_p50_ms: float
    tick_p99_ms: float
    physics_p50_ms: float
    server_p50_ms: float  # tick minus physics: the server's own work
    server_p99_ms: float
    pdus_per_s: float
    every_tick_pdus_per_s: float
    every_tick_p50_ms: float
    backend: str  # the physics backend the cases ran on


def moving_world(n: int, seed: int) -> LoadedWorld:
    rng = np.random.default_rng(seed)
    side = SPACING_M * np.sqrt(n)
    world = World(capacity=n + 256, gravity=(0.0, 0.0, 0.0))
    position = np.column_stack((rng.uniform(-side / 2, side / 2, (n, 2)), np.full(n, 1.0)))
    world.add_bodies(np.full(n, sphere(0.3).type), np.tile(sphere(0.3).dims, (n, 1)), position,
                     linear_velocity=np.column_stack((rng.normal(0, 1.5, (n, 2)), np.zeros(n))),
                     angular_velocity=rng.normal(0, 0.5, (n, 3)))
    return LoadedWorld(world, f"bench-{n}", "<bench>")


def _send_all(sender: socket.socket, target: tuple[str, int], outbox: Outbox) -> None:
    for datagrams in [d for _, d, _ in outbox.multicast] + [d for _, d in outbox.unicast]:
        for datagram in datagrams:
            with contextlib.suppress(BlockingIOError):  # the sink never reads: the kernel drops
                sender.sendto(datagram, target)


def run_case(n: int, subscribers: int, ticks: int, every_tick: bool, adaptive: bool = True,
             seed: int = 6, backend: str = "numpy") -> tuple[np.ndarray, np.ndarray, int]:
    """Per-tick total and physics seconds, and PDUs published, over ``ticks`` ticks."""
    loaded = moving_world(n, seed)
    settings = ServerSettings(tick_hz=TICK_HZ, rate_pdus=1e9, rate_bytes=1e12,
                              dr_heartbeat=1e-9 if every_tick else 5.0,
                              dr_position_threshold=1e-9 if every_tick else 1.0,
                              dr_orientation_threshold=1e-9 if every_tick else 3.0,
                              dr_adaptive=adaptive)
    server = Server(settings, loaded, "0" * 64, physics_backend=backend)
    rng = np.random.default_rng(seed + 1)
    side = SPACING_M * np.sqrt(n)
    for i in range(subscribers):
        server.clients.join(i, f"s{i}", ("127.0.0.1", 40000 + i), True, False, 0.0)
    if subscribers:  # spread the avatars over the field instead of the spawn row
        rows = server.world.rows(server.avatars.body)
        server.world.position[rows, :2] = rng.uniform(-side / 2, side / 2, (subscribers, 2))
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    target = sink.getsockname()
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.setblocking(False)
    totals, physics, pdus = [], [], 0
    dynamic = np.flatnonzero(server.world.kind == 1)
    try:
        for tick in range(ticks + 10):
            kick = rng.choice(dynamic, max(1, int(KICK_FRACTION * len(dynamic))), replace=False)
            server.world.linear_velocity[kick, :2] += rng.normal(0, 1.0, (len(kick), 2))
            started = time.perf_counter()
            out = run_tick(server, send=lambda part: _send_all(sender, target, part))
            elapsed = time.perf_counter() - started
            # multicast PDUs, and the Entity State PDUs relayed by unicast
            sent = (sum(count for _, _, count in out.multicast)
                    + out.answers.kinds["EntityStatePdu"] + out.published.kinds["EntityStatePdu"])
            if tick >= 10:  # the first ticks publish everything once (creation)
                totals.append(elapsed)
                physics.append(out.timings.seconds["step"])
                pdus += sent
    finally:
        sink.close()
        sender.close()
    return np.array(totals), np.array(physics), pdus


def resolve_backend(requested: str, n: int) -> str:
    """``requested`` resolved for the world of ``n`` moving spheres, as the daemon does."""
    choice = choose_backend(requested, moving_world(n, 6).world, 1.0 / TICK_HZ,
                            time.perf_counter)
    timed = "".join(f", {name} {ms:.2f} ms/step" for name, ms in choice.step_ms.items())
    fallback = f"; fallback: {choice.fallback}" if choice.fallback else ""
    print(f"... {n} entities: physics backend {choice.name} (asked {requested}{timed}"
          f"{fallback})", file=sys.stderr, flush=True)
    return choice.name


def measure(n: int, subscribers: int, ticks: int, backend: str = "numpy") -> CaseResult:
    total, physics, pdus = run_case(n, subscribers, ticks, every_tick=False, backend=backend)
    total_all, _, pdus_all = run_case(n, subscribers, max(ticks // 3, 10), every_tick=True,
                                      backend=backend)
    own = total - physics
    seconds = len(total) / TICK_HZ  # simulated seconds at the nominal rate
    seconds_all = len(total_all) / TICK_HZ
    ms = 1e3
    return CaseResult(
        n, subscribers, float(np.percentile(total, 50) * ms), float(np.percentile(total, 99) * ms),
        float(np.percentile(physics, 50) * ms), float(np.percentile(own, 50) * ms),
        float(np.percentile(own, 99) * ms), pdus / seconds, pdus_all / seconds_all,
        float(np.percentile(total_all, 50) * ms), backend)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, a few seconds")
    parser.add_argument("--json", dest="json_path", help="write the results here")
    parser.add_argument("--backend", choices=("numpy", "opencl", "auto"), default="numpy",
                        help="physics backend of the moving-sphere cases (default numpy)")
    args = parser.parse_args()
    sizes = (200, 1000) if args.quick else (1000, 10000)
    ticks = 30 if args.quick else 600  # p99 of 600 ticks: the 6th-worst, not the 2nd
    results = []
    for n in sizes:
        backend = resolve_backend(args.backend, n)
        for subs in (0, 100):
            print(f"... {n} entities, {subs} subscribers, {ticks} ticks", file=sys.stderr,
                  flush=True)
            results.append(measure(n, subs, ticks, backend))
    header = (f"{'entities':>8} {'subs':>4} {'tick p50':>9} {'tick p99':>9} {'physics':>8} "
              f"{'server p50':>10} {'server p99':>10} {'PDUs/s':>9} {'every-tick PDUs/s':>17} "
              f"{'ratio':>6} {'backend':>7}")
    print(header)
    metrics: dict[str, float] = {}
    for r in results:
        ratio = r.every_tick_pdus_per_s / max(r.pdus_per_s, 1.0)
        print(f"{r.entities:>8} {r.subscribers:>4} {r.tick_p50_ms:>8.2f}m {r.tick_p99_ms:>8.2f}m "
              f"{r.physics_p50_ms:>7.2f}m {r.server_p50_ms:>9.2f}m {r.server_p99_ms:>9.2f}m "
              f"{r.pdus_per_s:>9.0f} {r.every_tick_pdus_per_s:>17.0f} {ratio:>5.1f}x "
              f"{r.backend:>7}")
        key = f"{r.entities}e_{r.subscribers}s"
        metrics.update({
            f"tick_p50_ms_{key}": r.tick_p50_ms, f"tick_p99_ms_{key}": r.tick_p99_ms,
            f"physics_p50_ms_{key}": r.physics_p50_ms, f"server_p50_ms_{key}": r.server_p50_ms,
            f"server_p99_ms_{key}": r.server_p99_ms, f"pdus_per_s_{key}": r.pdus_per_s,
            f"every_tick_pdus_per_s_{key}": r.every_tick_pdus_per_s,
            f"every_tick_tick_p50_ms_{key}": r.every_tick_p50_ms,
            f"pdu_ratio_vs_every_tick_{key}": ratio,
        })
    big = f"{sizes[-1]}e_0s"
    targets = {f"tick_p99_ms_{big}": {"value": metrics[f"tick_p99_ms_{big}"], "op": "<=",
                                       "target": BUDGET_MS}}
    print(f"target: {sizes[-1]} entities at 60 Hz, p99 tick <= {BUDGET_MS:.1f} ms: "
          f"measured {metrics[f'tick_p99_ms_{big}']:.2f} ms "
          f"(server's own work p99 {metrics[f'server_p99_ms_{big}']:.2f} ms)")
    print("... default world, no clients", file=sys.stderr, flush=True)
    idle = measure_idle(300 if args.quick else 1200)
    idle_values, idle_targets = idle_metrics(idle)
    metrics.update(idle_values)
    targets.update(idle_targets)
    print(describe(idle))
    print("... default world, one haptic client, against idle", file=sys.stderr, flush=True)
    haptic = measure_haptic()  # the idle window's length even with --quick: it settles
    haptic_values, haptic_targets = haptic_metrics(haptic)
    metrics.update(haptic_values)
    targets.update(haptic_targets)
    print(describe_haptic(haptic))
    if args.json_path:
        with open(args.json_path, "w") as handle:
            json.dump({"benchmark": "server", "metrics": metrics, "targets": targets,
                       "backend": {f"{r.entities}e": r.backend for r in results}}, handle,
                      indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())

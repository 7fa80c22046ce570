"""The load test's figure: how many walking avatar clients one server holds at 30 Hz with
10,000 entities, interest management on, tick p99 <= 33 ms, latency p99 <= 50 ms and loss
<= 0.1 % on loopback (the knee of ``dve loadtest --find-knee``), then a profile of the
server.

Every step is a real run: a spawned ``dve server`` with a generated world of 10,000
entities (static props, a ground plane), the bots in worker processes on the same machine
(they share its cores with the server: on a 2-core machine the knee is as much the
clients' as the server's), real sockets, Join, snapshots and multicast memberships.

Two knees, because this machine's two cores are shared with other engineers' work:

- the issue's knee (wall-clock tick p99 within 33 ms, latency p99 within 50 ms, loss
  within 0.1 %, every client joined): what a user sees on this machine as it is now;
- the CPU knee: the server's CPU time per tick within the 33 ms budget (loss and joins as
  above): what one server holds with a core to itself, blind to the waits for a core that
  inflate every wall-clock figure on a loaded machine.

Comparison in the same run: the CPU knee with the server's adaptive dead-reckoning policy
switched off (``--no-dr-adaptive``), one of the two costs the profile shows. Peer anchor
(not measured here, from /work/shared/README.md): OpenSimulator holds about 100 avatars per
region on one server; the ratio to it is reported.

    python bench/bench_loadtest.py [--quick] [--json PATH] [--out DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import socket
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from dve.client.loadtest.main import LoadTestOptions, find_knee, run_loadtest
from dve.client.loadtest.world import write_world
from dve.client.session import Session as ClientSession
from dve.protocol.extension import AvatarControlPdu
from dve.protocol.logs import RateLimitedLog, configure
from dve.server.app import Server, load_server_world
from dve.server.config import ServerSettings
from dve.server.control import ControlHandler
from dve.server.pipeline import run_tick

TICK_HZ = 30.0
ENTITIES = 10_000
TARGET_TICK_P99_MS = 33.0
TARGET_LATENCY_P99_MS = 50.0
TARGET_LOSS_PCT = 0.1
TARGET_CLIENTS = 1000
OPENSIM_AVATARS = 100  # per region on one server (README anchor)
JOINS_PER_S = 10.0  # ramp pace: every join costs the server a 10,000-entity snapshot
REFINE_STEPS = 2  # bisections after the doubling search's first failure
AT_KNEE = ("tick_p99_ms", "latency_p99_ms", "loss_pct", "join_p99_s", "server_cpu_pct",
           "server_cpu_ms_per_tick", "workers_cpu_pct", "down_bytes_per_s_per_client",
           "up_bytes_per_s_per_client", "tick_rate", "dr_error_p95_m")


def _progress(label: str):
    def on_step(clients: int, ok: bool, report: dict) -> None:
        s = report["summary"]
        print(f"... {label}: {clients:>5} clients {'held' if ok else 'FAILED'}: "
              f"tick p99 {s['tick_p99_ms']} ms, latency p99 {s['latency_p99_ms']} ms, "
              f"loss {s['loss_pct']} %, joined {s['clients_joined']:.0f}, "
              f"server CPU {s['server_cpu_pct']} % ({s['server_cpu_ms_per_tick']} ms/tick), "
              f"workers CPU {s['workers_cpu_pct']} %",
              file=sys.stderr, flush=True)
    return on_step


def cpu_holds(summary: dict) -> bool:
    """The CPU knee's test: server CPU per tick within the budget, loss within 0.1 %, every
    client joined."""
    cpu = summary.get("server_cpu_ms_per_tick")
    loss = summary.get("loss_pct")
    return (summary.get("join_failures") == 0 and cpu is not None and loss is not None
            and cpu <= 1000.0 / TICK_HZ and loss <= TARGET_LOSS_PCT)


def search(base: LoadTestOptions, label: str, max_clients: int, holds=None) -> dict:
    """One knee search: clients doubling from ``base.clients``, then two bisections, ramps
    at JOINS_PER_S."""
    report = find_knee(base, step=base.clients, factor=2.0, max_clients=max_clients,
                       latency_limit_ms=TARGET_LATENCY_P99_MS, join_rate=JOINS_PER_S,
                       on_step=_progress(label), holds=holds, refine=REFINE_STEPS)
    knee = report["knee"]["clients"]
    return {"knee": knee or 0, "summary": report["summary"], "steps": report["knee"]["steps"],
            "from_step": knee or report["knee"]["steps"][0]["clients"]}


# ---------------------------------------------------------------------- server alone
def server_alone(entities: int, clients: int, ticks: int, seed: int = 6,
                 profile: bool = False, adaptive: bool = True) -> tuple[np.ndarray, str]:
    """CPU ms per tick of an in-process server with ``clients`` walking avatars: their
    signed heartbeats and AvatarControl datagrams through the real control handler (one of
    each per client per second, a new heading every ~3 s), the tick, and the datagrams sent
    to a local sink. No load generator shares the process, and CPU time is blind to waits
    for a core: this is what the server needs of one core (kernel multicast fan-out to
    member sockets excluded). Returns the per-tick CPU ms and, with ``profile``, the
    pyinstrument text."""
    rng = np.random.default_rng(seed)
    loaded, world_hash = load_server_world(str(write_world(Path(tempfile.mkdtemp()), entities)))
    # every bot joins before the first heartbeats: all of them are pending at once
    server = Server(ServerSettings(tick_hz=TICK_HZ, max_clients=clients + 1,
                                   max_pending=clients + 1, dr_adaptive=adaptive),
                    loaded, world_hash)
    handler = ControlHandler(server, RateLimitedLog(configure(False, "error")), 0.0)
    bots = []
    for i in range(clients):
        session = ClientSession(f"b{i}", True, True)
        session.join_datagram()
        address = ("127.0.0.1", 20000 + i)
        welcome = server.clients.join(session.nonce, f"b{i}", address, True, True, 0.0)
        session.accept_welcome(welcome, 0.0)
        bots.append((session, address))
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.setblocking(False)
    heading = rng.uniform(-np.pi, np.pi, clients)
    spent = []
    profiler = None
    try:
        for tick in range(ticks + 10):
            now = tick / TICK_HZ
            if tick == 10 and profile:
                from pyinstrument import Profiler

                profiler = Profiler(interval=0.0005)
                profiler.start()
            turning = rng.random(clients) < 1.0 / (3.0 * TICK_HZ)
            heading[turning] = rng.uniform(-np.pi, np.pi, int(turning.sum()))
            due = np.flatnonzero((np.arange(clients) + tick) % int(TICK_HZ) == 0)
            inbound = []  # the bots' datagrams are made before the clock starts
            for i in np.union1d(due, np.flatnonzero(turning)).tolist():
                session, address = bots[i]
                velocity = (1.5 * math.cos(heading[i]), 1.5 * math.sin(heading[i]), 0.0)
                inbound.append((session.seal([AvatarControlPdu(
                    entity_id=session.welcome.avatar, velocity=velocity).encode()]), address))
            inbound += [(bots[i][0].heartbeat_datagram(now), bots[i][1]) for i in due.tolist()]
            started = time.process_time()
            for datagram, address in inbound:
                handler.handle(datagram, address, now)
            outbox = run_tick(server)
            target = sink.getsockname()
            for datagrams in ([outbox.events] + [d for _, d, _ in outbox.multicast]
                              + [d for _, d in outbox.unicast]):
                for datagram in datagrams:
                    with contextlib.suppress(BlockingIOError):
                        sender.sendto(datagram, target)
            if tick >= 10:
                spent.append((time.process_time() - started) * 1e3)
    finally:
        sink.close()
        sender.close()
    text = ""
    if profiler is not None:
        profiler.stop()
        text = profiler.output_text(unicode=False, color=False)
    return np.array(spent), text


def server_alone_knee(entities: int, counts: list[int], ticks: int, adaptive: bool = True
                      ) -> tuple[int, list, str]:
    """Largest client count whose CPU tick p99 fits the budget; the rows; a profile there."""
    rows, best = [], 0
    for clients in counts:
        spent, _ = server_alone(entities, clients, ticks, adaptive=adaptive)
        p50, p99 = np.percentile(spent, [50, 99])
        rows.append((clients, float(p50), float(p99)))
        print(f"... server alone{'' if adaptive else ', no adaptive DR'}: {clients:>5} "
              f"clients, CPU per tick p50 {p50:.1f} ms, p99 {p99:.1f} ms",
              file=sys.stderr, flush=True)
        if p99 > 1000.0 / TICK_HZ:
            break
        best = clients
    _, text = server_alone(entities, max(best, counts[0]), max(ticks // 2, 20), profile=True,
                           adaptive=adaptive)
    return best, rows, text


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, short steps")
    parser.add_argument("--json", dest="json_path", help="write the results here")
    parser.add_argument("--out", type=Path, default=Path("/tmp/dve-bench-loadtest"),
                        help="folder for the runs' reports and the server profile")
    parser.add_argument("--start", type=int, help="clients of the first step")
    parser.add_argument("--max-clients", type=int, help="stop the search here")
    parser.add_argument("--profile-clients", type=int,
                        help="clients of the profiled run (default: the knee, at least "
                             "100; 8 with --quick)")
    args = parser.parse_args()
    quick = args.quick
    start = args.start or (4 if quick else 10)
    max_clients = args.max_clients or (16 if quick else 2560)
    base = LoadTestOptions(clients=start, entities=1000 if quick else ENTITIES,
                           duration=4.0 if quick else 15.0, tick_hz=TICK_HZ,
                           behaviour="wander", processes=1 if quick else 2, quiet=True,
                           out=args.out / "default")
    started = time.monotonic()
    counts = [10, 20, 40] if quick else [100, 200, 400, 800, 1000, 1200, 1600, 2400, 3200]
    alone, alone_rows, alone_profile = server_alone_knee(base.entities, counts,
                                                         20 if quick else 90)
    alone_plain, plain_rows, _ = server_alone_knee(base.entities, counts, 20 if quick else 90,
                                                   adaptive=False)
    shipped = search(base, "issue's knee", max_clients)
    cpu = search(replace(base, out=args.out / "cpu"), "CPU knee", max_clients, cpu_holds)
    switched = search(replace(base, server_args=("--no-dr-adaptive",),
                              out=args.out / "cpu-no-dr-adaptive"), "CPU knee, no adaptive DR",
                      max_clients, cpu_holds)
    profile_clients = args.profile_clients or max(cpu["knee"], 8 if quick else 100)
    print(f"... profiling the server at {profile_clients} clients", file=sys.stderr, flush=True)
    profiled = run_loadtest(replace(base, clients=profile_clients,
                                    ramp=max(5.0, profile_clients / JOINS_PER_S),
                                    profile_server=True, out=args.out / "profile"))
    profile_text = (args.out / "profile" / "server-profile.txt").read_text()
    s = shipped["summary"]
    metrics = {"knee_clients": float(shipped["knee"]),
               "server_alone_knee_clients": float(alone),
               "server_alone_knee_clients_no_dr_adaptive": float(alone_plain),
               "server_alone_ratio_no_dr_adaptive": alone_plain / max(alone, 1),
               "cpu_knee_clients": float(cpu["knee"]),
               "cpu_knee_clients_no_dr_adaptive": float(switched["knee"]),
               "cpu_knee_ratio_no_dr_adaptive": switched["knee"] / max(cpu["knee"], 1),
               "knee_ratio_vs_opensim_100": shipped["knee"] / OPENSIM_AVATARS,
               "cpu_knee_ratio_vs_opensim_100": cpu["knee"] / OPENSIM_AVATARS,
               "entities": float(base.entities), "tick_hz": TICK_HZ,
               "figures_from_step_clients": float(shipped["from_step"]),
               "profile_clients": float(profile_clients),
               "profile_run_tick_p99_ms": profiled["summary"]["tick_p99_ms"] or -1.0,
               "profile_run_server_cpu_ms_per_tick":
                   profiled["summary"]["server_cpu_ms_per_tick"] or -1.0,
               "search_seconds": time.monotonic() - started}
    for label, rows in (("", alone_rows), ("_no_dr_adaptive", plain_rows)):
        for clients, p50, p99 in rows:
            metrics[f"server_alone_cpu_tick_p50_ms_{clients}c{label}"] = p50
            metrics[f"server_alone_cpu_tick_p99_ms_{clients}c{label}"] = p99
    for key in AT_KNEE:
        metrics[f"{key}_at_knee"] = float(s[key]) if s.get(key) is not None else -1.0
        value = cpu["summary"].get(key)
        metrics[f"{key}_at_cpu_knee"] = float(value) if value is not None else -1.0
    targets = {
        "tick_p99_ms_at_knee": {"value": metrics["tick_p99_ms_at_knee"], "op": "<=",
                                "target": TARGET_TICK_P99_MS},
        "latency_p99_ms_at_knee": {"value": metrics["latency_p99_ms_at_knee"], "op": "<=",
                                   "target": TARGET_LATENCY_P99_MS},
        "loss_pct_at_knee": {"value": metrics["loss_pct_at_knee"], "op": "<=",
                             "target": TARGET_LOSS_PCT},
        "knee_clients": {"value": metrics["knee_clients"], "op": ">=",
                         "target": float(TARGET_CLIENTS)},
        "cpu_knee_clients": {"value": metrics["cpu_knee_clients"], "op": ">=",
                             "target": float(TARGET_CLIENTS)},
        "server_alone_knee_clients": {"value": metrics["server_alone_knee_clients"],
                                      "op": ">=", "target": float(TARGET_CLIENTS)},
    }
    print(f"{'server alone (CPU ms/tick)':<26} {'clients':>7} {'p50':>7} {'p99':>7} "
          f"{'p50 no-adapt':>12} {'p99 no-adapt':>12}")
    plain = {c: (a, b) for c, a, b in plain_rows}
    for clients, p50, p99 in alone_rows:
        q50, q99 = plain.get(clients, (float("nan"), float("nan")))
        print(f"{'':<26} {clients:>7} {p50:>7.1f} {p99:>7.1f} {q50:>12.1f} {q99:>12.1f}")
    print(f"server alone knee (CPU p99 <= {1000 / TICK_HZ:.1f} ms): {alone} clients "
          f"({alone_plain} without adaptive DR)")
    print(f"{'search':<26} {'knee':>6} {'steps (x = did not hold)'}")
    for label, result in (("issue's knee", shipped), ("CPU knee", cpu),
                          ("CPU knee, no adaptive DR", switched)):
        steps = ", ".join(f"{st['clients']}{'' if st['held'] else ' x'}"
                          for st in result["steps"])
        print(f"{label:<26} {result['knee']:>6} {steps}")
    print(f"{'figure':<30} {'issue knee':>12} {'CPU knee':>12}   (-1: not measured)")
    for key in AT_KNEE:
        print(f"{key:<30} {metrics[f'{key}_at_knee']:>12.4g} "
              f"{metrics[f'{key}_at_cpu_knee']:>12.4g}")
    if not shipped["knee"]:
        print(f"no step held the issue's criteria: its column is the first step "
              f"({shipped['from_step']} clients)")
    print(f"ratio vs OpenSimulator's ~{OPENSIM_AVATARS} avatars/region (README anchor): "
          f"issue knee {metrics['knee_ratio_vs_opensim_100']:.2f}x, CPU knee "
          f"{metrics['cpu_knee_ratio_vs_opensim_100']:.2f}x; CPU knee without adaptive DR / "
          f"shipped: {metrics['cpu_knee_ratio_no_dr_adaptive']:.2f}x")
    print(f"target: >= {TARGET_CLIENTS} clients: measured {shipped['knee']}")
    print(f"server profile at {profile_clients} clients (pyinstrument, top of the tree):")
    print("\n".join(profile_text.splitlines()[:45]))
    if args.json_path:
        path = Path(args.json_path)
        with open(path, "w") as handle:
            json.dump({"benchmark": "loadtest", "metrics": metrics, "targets": targets},
                      handle, indent=2)
        path.with_name(f"{path.stem}_profile.txt").write_text(
            f"# dve server under the load test, {profile_clients} clients\n{profile_text}\n"
            f"# server alone (in-process), {max(alone, counts[0])} clients\n{alone_profile}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The load test's figure: how many walking avatar clients one server holds at 30 Hz with
10,000 entities, interest management on, tick p99 <= 33 ms, latency p99 <= 50 ms and loss
<= 0.1 % on loopback (the knee of ``dve loadtest --find-knee``), then a profile of the
server at the knee.

Every step is a real run: a spawned ``dve server`` with a generated world of 10,000
entities (static props, a ground plane), the bots in worker processes on the same machine
(they share its cores with the server: on a 2-core machine the knee is as much the
clients' as the server's), real sockets, Join, snapshots and multicast memberships.

Comparison in the same run: the same knee search with the server's adaptive dead-reckoning
policy switched off (``--no-dr-adaptive``), the part the profile shows as the largest cost
(the shadow models of every entity, static ones included). Peer anchor (not measured here,
from /work/shared/README.md): OpenSimulator holds about 100 avatars per region on one
server; the ratio to it is reported.

    python bench/bench_loadtest.py [--quick] [--json PATH] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from dve.client.loadtest import LoadTestOptions, find_knee, run_loadtest

TICK_HZ = 30.0
ENTITIES = 10_000
TARGET_TICK_P99_MS = 33.0
TARGET_LATENCY_P99_MS = 50.0
TARGET_LOSS_PCT = 0.1
TARGET_CLIENTS = 1000
OPENSIM_AVATARS = 100  # per region on one server (README anchor)
JOINS_PER_S = 10.0  # ramp pace: every join costs the server a 10,000-entity snapshot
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


def search(base: LoadTestOptions, label: str, max_clients: int) -> dict:
    """One knee search: clients doubling from ``base.clients``, ramps at JOINS_PER_S."""
    report = find_knee(base, step=base.clients, factor=2.0, max_clients=max_clients,
                       latency_limit_ms=TARGET_LATENCY_P99_MS, join_rate=JOINS_PER_S,
                       on_step=_progress(label))
    knee = report["knee"]["clients"]
    return {"knee": knee or 0, "summary": report["summary"], "steps": report["knee"]["steps"],
            "from_step": knee or report["knee"]["steps"][0]["clients"]}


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
                           duration=4.0 if quick else 20.0, tick_hz=TICK_HZ,
                           behaviour="wander", processes=1 if quick else 2, quiet=True,
                           out=args.out / "default")
    started = time.monotonic()
    shipped = search(base, "server as shipped", max_clients)
    switched = search(replace(base, server_args=("--no-dr-adaptive",),
                              out=args.out / "no-dr-adaptive"), "no adaptive DR", max_clients)
    profile_clients = args.profile_clients or max(shipped["knee"], 8 if quick else 100)
    print(f"... profiling the server at {profile_clients} clients", file=sys.stderr, flush=True)
    profiled = run_loadtest(replace(base, clients=profile_clients,
                                    ramp=max(5.0, profile_clients / JOINS_PER_S),
                                    profile_server=True, out=args.out / "profile"))
    profile_text = (args.out / "profile" / "server-profile.txt").read_text()
    s = shipped["summary"]
    metrics = {"knee_clients": float(shipped["knee"]),
               "knee_clients_no_dr_adaptive": float(switched["knee"]),
               "knee_ratio_no_dr_adaptive": switched["knee"] / max(shipped["knee"], 1),
               "knee_ratio_vs_opensim_100": shipped["knee"] / OPENSIM_AVATARS,
               "entities": float(base.entities), "tick_hz": TICK_HZ,
               "figures_from_step_clients": float(shipped["from_step"]),
               "profile_clients": float(profile_clients),
               "profile_run_tick_p99_ms": profiled["summary"]["tick_p99_ms"] or -1.0,
               "profile_run_server_cpu_ms_per_tick":
                   profiled["summary"]["server_cpu_ms_per_tick"] or -1.0,
               "search_seconds": time.monotonic() - started}
    for key in AT_KNEE:
        metrics[f"{key}_at_knee"] = float(s[key]) if s.get(key) is not None else -1.0
    targets = {
        "tick_p99_ms_at_knee": {"value": metrics["tick_p99_ms_at_knee"], "op": "<=",
                                "target": TARGET_TICK_P99_MS},
        "latency_p99_ms_at_knee": {"value": metrics["latency_p99_ms_at_knee"], "op": "<=",
                                   "target": TARGET_LATENCY_P99_MS},
        "loss_pct_at_knee": {"value": metrics["loss_pct_at_knee"], "op": "<=",
                             "target": TARGET_LOSS_PCT},
        "knee_clients": {"value": metrics["knee_clients"], "op": ">=",
                         "target": float(TARGET_CLIENTS)},
    }
    print(f"{'configuration':<22} {'knee':>6} {'steps (x = did not hold)'}")
    for label, result in (("server as shipped", shipped), ("no adaptive DR", switched)):
        steps = ", ".join(f"{st['clients']}{'' if st['held'] else ' x'}"
                          for st in result["steps"])
        print(f"{label:<22} {result['knee']:>6} {steps}")
    print(f"figures at {'the knee' if shipped['knee'] else 'the first step (none held)'} "
          f"({shipped['from_step']} clients):")
    for key in AT_KNEE:
        print(f"  {key:<30} {metrics[f'{key}_at_knee']:.4g}")
    print(f"ratio vs OpenSimulator's ~{OPENSIM_AVATARS} avatars/region (README anchor): "
          f"{metrics['knee_ratio_vs_opensim_100']:.2f}x; no adaptive DR / shipped: "
          f"{metrics['knee_ratio_no_dr_adaptive']:.2f}x")
    print(f"target: >= {TARGET_CLIENTS} clients: measured {shipped['knee']}")
    print("server profile at the knee (pyinstrument, top of the tree):")
    print("\n".join(profile_text.splitlines()[:45]))
    if args.json_path:
        path = Path(args.json_path)
        with open(path, "w") as handle:
            json.dump({"benchmark": "loadtest", "metrics": metrics, "targets": targets},
                      handle, indent=2)
        path.with_name(f"{path.stem}_profile.txt").write_text(profile_text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The server's counters: Prometheus metrics (own registry) plus the totals ``dve status`` reads.

Everything is counted in bulk (``inc(n)`` once per tick or per datagram), never per entity.
"""

from __future__ import annotations

import collections
import socket
import time
from collections.abc import Awaitable, Callable

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from dve.server.metrics_http import MetricsEndpoint

_TICK_BUCKETS = (0.001, 0.002, 0.004, 0.008, 0.012, 0.0167, 0.025, 0.033, 0.05, 0.1, 0.25)
#: Tick durations kept for the live p50/p99.
TICK_WINDOW = 600


class ServerMetrics:
    """All counters of one server process."""

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.tick_seconds = Histogram("dve_tick_seconds", "Duration of one tick's work",
                                      buckets=_TICK_BUCKETS, registry=r)
        self.stage_seconds = Counter("dve_tick_stage_seconds",
                                     "Seconds spent in each stage of the tick (drain and the "
                                     "pipeline's stages, server/pipeline.py)", ["stage"],
                                     registry=r)
        self.overruns = Counter("dve_tick_overruns", "Ticks whose work exceeded the period",
                                registry=r)
        self.catchup_steps = Counter("dve_physics_catchup_steps",
                                     "Physics steps run without publishing to catch up",
                                     registry=r)
        self.lagged_seconds = Counter("dve_tick_lag_dropped_seconds",
                                      "Wall time the simulation fell behind and let go",
                                      registry=r)
        self.entities = Gauge("dve_entities", "Entities by kind", ["kind"], registry=r)
        self.clients = Gauge("dve_clients", "Joined clients", registry=r)
        self.pdus_in = Counter("dve_pdus_in", "PDUs received by type", ["type"], registry=r)
        self.pdus_out = Counter("dve_pdus_out", "PDUs sent by type", ["type"], registry=r)
        self.bytes_in = Counter("dve_bytes_in", "Datagram bytes received", registry=r)
        self.bytes_out = Counter("dve_bytes_out", "Datagram bytes sent", registry=r)
        self.rejects = Counter("dve_rejects", "Datagrams or PDUs rejected by reason", ["reason"],
                               registry=r)
        self.groups = Gauge("dve_multicast_groups", "Multicast groups published to", registry=r)
        self.snapshot_requests = Counter("dve_snapshot_requests", "Late-join snapshots served",
                                         registry=r)
        self.disk_snapshots = Counter("dve_disk_snapshots", "World snapshots written to disk",
                                      registry=r)
        self.recovery_requests = Counter("dve_recovery_requests", "Nacks answered", registry=r)
        self.recovery_resent = Counter("dve_recovery_resent", "Event PDUs resent by unicast",
                                       registry=r)
        self.recovery_gone = Counter("dve_recovery_gone", "Gone answers", registry=r)
        self.recovery_bytes = Counter("dve_recovery_bytes", "Bytes of resent event datagrams",
                                      registry=r)
        self.recovery_deferred = Counter(
            "dve_recovery_deferred", "Events a Nack asked for, left for a later Nack because "
            "the recovery budget was spent", registry=r)
        self.recovery_refused = Counter(
            "dve_recovery_refused", "Nacks whose gap exceeded one burst of the recovery budget "
            "(answered with Gone: re-sync)", registry=r)
        self.inbound_dropped = Counter("dve_inbound_dropped",
                                       "Datagrams the socket queue dropped", registry=r)
        self.totals = collections.Counter[str]()
        self.tick_times: collections.deque[float] = collections.deque(maxlen=TICK_WINDOW)
        self._rate_mark = (time.monotonic(), collections.Counter[str]())
        self.rates: dict[str, float] = {}

    async def serve(self, host: str, port: int, sock: socket.socket | None = None
                    ) -> Callable[[], Awaitable[None]]:
        """Expose /metrics over HTTP on the running loop (no threads), on ``host:port`` or
        the bound ``sock``; returns its stop."""
        endpoint = MetricsEndpoint(self.registry, lambda: self.reject("metrics_connection_evicted"))
        await endpoint.start(host, port, sock)
        return endpoint.stop

    # ------------------------------------------------------------------ counting
    def received(self, kind: str) -> None:
        self.pdus_in.labels(kind).inc()
        self.totals["pdus_in"] += 1

    def received_bytes(self, n_bytes: int) -> None:
        self.bytes_in.inc(n_bytes)
        self.totals["bytes_in"] += n_bytes

    def sent(self, kind: str, n_pdus: int) -> None:
        self.pdus_out.labels(kind).inc(n_pdus)
        self.totals["pdus_out"] += n_pdus

    def sent_bytes(self, n_bytes: int) -> None:
        self.bytes_out.inc(n_bytes)
        self.totals["bytes_out"] += n_bytes

    def reject(self, reason: str, n: int = 1) -> None:
        self.rejects.labels(reason).inc(n)
        self.totals["rejects"] += n
        self.totals[f"rejects_{reason}"] += n

    def tick(self, seconds: float, stages: dict[str, float] | None = None) -> None:
        """One tick's duration, and the seconds of each of its stages."""
        for stage, spent in (stages or {}).items():
            self.stage_seconds.labels(stage).inc(spent)
        self.tick_seconds.observe(seconds)
        self.tick_times.append(seconds)
        self.totals["ticks"] += 1

    def update_rates(self, now: float) -> None:
        """Per-second rates since the last call (called about once a second)."""
        mark, before = self._rate_mark
        span = now - mark
        if span <= 0:
            return
        self.rates = {f"{k}_per_s": (self.totals[k] - before[k]) / span
                      for k in ("pdus_in", "pdus_out", "bytes_in", "bytes_out", "rejects",
                                "ticks")}
        self._rate_mark = (now, collections.Counter(self.totals))

    def tick_percentiles(self) -> tuple[float, float]:
        """(p50, p99) of the recent tick durations, seconds."""
        if not self.tick_times:
            return 0.0, 0.0
        p50, p99 = np.percentile(np.fromiter(self.tick_times, float), [50, 99])
        return float(p50), float(p99)

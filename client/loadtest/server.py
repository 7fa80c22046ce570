"""The server side of a load test: start a ``dve server`` (or name a running one) and read
its figures once a second — StatusReport over the control port, the Prometheus text from
the metrics port, CPU and memory from psutil.

A spawned server gets free ports and a multicast port of its own, so a load test on the
host's loopback never mixes with another server's groups (inside a test namespace the
defaults would do as well).
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from prometheus_client.parser import text_string_to_metric_families

from dve.client.status import StatusUnavailable, query_status
from dve.extras import require
from dve.protocol.transport import free_port

psutil = require("psutil", "loadtest")

START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 10.0
HTTP_TIMEOUT_S = 2.0


class ServerStartError(RuntimeError):
    """The spawned server exited or did not say where it listens in time."""


@dataclass(frozen=True)
class ServerAddress:
    """Where the load test finds a server; ``metrics_port`` 0 = no metrics endpoint."""

    host: str = "127.0.0.1"
    control_port: int = 3001
    session_group: str = "239.255.0.1"
    multicast_port: int = 3000
    metrics_port: int = 9300

    @classmethod
    def parse(cls, text: str, metrics_port: int = 9300) -> ServerAddress:
        """``HOST:PORT`` of a running server's control port."""
        host, _, port = text.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"{text!r} is not HOST:PORT")
        return cls(host=host, control_port=int(port), metrics_port=metrics_port)


@dataclass
class SpawnedServer:
    """A ``dve server`` child process and where it listens."""

    process: subprocess.Popen[str]
    address: ServerAddress
    log_path: Path

    def stop(self) -> int | None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(STOP_TIMEOUT_S)
        return self.process.returncode


@contextlib.contextmanager
def spawn_server(world: Path, tick_hz: float, max_clients: int, log_path: Path,
                 extra_args: tuple[str, ...] = (), profile: Path | None = None,
                 physics_backend: str = "numpy") -> Iterator[SpawnedServer]:
    """Start ``dve server`` on free ports with ``world``; stops it on exit. Its log lines
    (info: start, joins, time-outs, warnings, stop) go to ``log_path``. With ``profile``,
    the server runs under pyinstrument, which writes its text report there when the
    server exits."""
    address = ServerAddress(control_port=free_port(), multicast_port=free_port(),
                            metrics_port=free_port(socket.SOCK_STREAM))
    runner = ["-m", "pyinstrument", "-r", "text", "-o", str(profile)] if profile else []
    argv = [sys.executable, *runner, "-m", "dve", "server", "--world", str(world),
            "--tick-hz", str(tick_hz), "--control-port", str(address.control_port),
            "--snapshot-port", str(free_port(socket.SOCK_STREAM)),
            "--metrics-port", str(address.metrics_port), "--port", str(address.multicast_port),
            "--max-clients", str(max_clients), "--physics-backend", physics_backend,
            "--log-level", "info", *extra_args]
    with open(log_path, "w") as log:
        process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=log, text=True)
    server = SpawnedServer(process, address, log_path)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.append(process.stdout.readline()),
                              daemon=True)
    reader.start()
    reader.join(START_TIMEOUT_S)
    try:
        if not lines or "listening" not in lines[0]:
            tail = log_path.read_text(errors="replace")[-400:].strip()
            raise ServerStartError(f"dve server did not start within {START_TIMEOUT_S:.0f} s"
                                   f" (exit {process.poll()}): {tail}")
        yield server
    finally:
        server.stop()


def parse_metrics(text: str) -> dict[str, object]:
    """The figures the report uses from the Prometheus text: the tick histogram's
    cumulative buckets, its count and sum, overruns, inbound drops, rejects."""
    out: dict[str, object] = {"tick_buckets": {}, "rejects": {}}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            name, labels, value = sample.name, sample.labels, sample.value
            if name == "dve_tick_seconds_bucket":
                out["tick_buckets"][float(labels["le"])] = value  # type: ignore[index]
            elif name in ("dve_tick_seconds_count", "dve_tick_seconds_sum",
                          "dve_tick_overruns_total", "dve_inbound_dropped_total",
                          "dve_bytes_out_total", "dve_bytes_in_total",
                          "dve_tick_lag_dropped_seconds_total"):
                out[name] = value
            elif name == "dve_rejects_total":
                out["rejects"][labels["reason"]] = value  # type: ignore[index]
    return out


@dataclass
class ServerSample:
    """One second of the server's figures (``None`` where a source did not answer)."""

    t: float
    status: dict[str, float] | None
    status_at: float | None  # monotonic time the StatusReport arrived (rates use it)
    metrics: dict[str, object] | None
    cpu_percent: float | None
    rss_mb: float | None
    cpu_seconds: float | None  # user + system so far: CPU per tick, blind to preemption


@dataclass
class ServerWatch:
    """Reads the server's figures; ``pid`` (a spawned server) adds CPU and memory."""

    address: ServerAddress
    pid: int | None = None
    _process: psutil.Process | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        if self.pid is not None:
            with contextlib.suppress(psutil.Error):
                self._process = psutil.Process(self.pid)
                self._process.cpu_percent(None)

    def _metrics(self) -> dict[str, object] | None:
        if not self.address.metrics_port:
            return None
        url = f"http://{self.address.host}:{self.address.metrics_port}/metrics"
        try:
            with urllib.request.urlopen(url, timeout=HTTP_TIMEOUT_S) as answer:
                return parse_metrics(answer.read().decode("utf-8", "replace"))
        except (OSError, ValueError):
            return None

    def _status(self) -> tuple[dict[str, float] | None, float | None]:
        try:
            status = query_status((self.address.host, self.address.control_port), 1.5)
        except (StatusUnavailable, OSError):
            return None, None
        return status, time.monotonic()

    def _usage(self) -> tuple[float | None, float | None, float | None]:
        if self._process is None:
            return None, None, None
        try:
            times = self._process.cpu_times()
            return (self._process.cpu_percent(None), self._process.memory_info().rss / 2**20,
                    times.user + times.system)
        except psutil.Error:
            return None, None, None

    async def sample(self, t: float) -> ServerSample:
        (status, at), metrics = await asyncio.gather(asyncio.to_thread(self._status),
                                                     asyncio.to_thread(self._metrics))
        return ServerSample(t, status, at, metrics, *self._usage())


def wait_until_answers(address: ServerAddress, timeout: float) -> dict[str, float]:
    """The first StatusReport of a server named by ``--server`` (bounded)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return query_status((address.host, address.control_port), 1.5)
        except (StatusUnavailable, OSError) as exc:
            if time.monotonic() > deadline:
                raise ServerStartError(f"no server answers at {address.host}:"
                                       f"{address.control_port}: {exc}") from exc

"""``dve server``: the process around the tick loop — sockets, signals, pidfile, shutdown.

Exit codes: 0 after a clean shutdown (SIGTERM/SIGINT), 1 on a runtime failure (a port in
use, a socket error), 2 on bad configuration (a setting, the world file, a pidfile held by
a live process, ``--restore`` with snapshots of which none can be restored). SIGHUP re-reads
the config file and environment and applies the reloadable settings
(:data:`dve.server.config.RELOADABLE`).

Snapshots (:mod:`dve.server.disk_snapshot`): every ``snapshot_interval`` and at shutdown,
the world file's moving bodies go to ``snapshot_dir``; a write that fails is logged and
counted, and the server goes on. ``--restore`` applies the newest snapshot that passes every
check, logging each file it skips and why. With no snapshot file in the folder (a first
start) it starts from the world file with a warning. With files of which none is good it
exits 2: starting over from the world file instead would silently throw the saved world
away (and the rotation would then prune the files an operator could still rescue), so the
operator decides, as with a database that will not open a damaged store.

Shutdown (within 2 s): stop ticking, announce Stop/Freeze on the session group after the
pending event PDUs, write the final snapshot, close every socket.
"""

from __future__ import annotations

import asyncio
import gc
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path

from dve.protocol.logs import EventLog, RateLimitedLog
from dve.protocol.transport import (
    ControlPort,
    LateJoinService,
    MulticastConfig,
    MulticastSender,
    new_event_loop,
)
from dve.server.app import Server, load_server_world
from dve.server.config import ConfigError, ServerSettings, reloaded
from dve.server.control import ControlHandler
from dve.server.disk_snapshot import (
    SnapshotError,
    SnapshotScope,
    SnapshotSeries,
    disk_snapshot,
    restore_latest,
    write_atomic,
)
from dve.server.entities import EntityLimitError
from dve.server.listening import ListeningSockets
from dve.server.metrics import ServerMetrics
from dve.server.reliability import SESSION_CHANNEL
from dve.server.start import EXIT_CONFIG, EXIT_FAILURE, EXIT_OK
from dve.server.tick import TickLoop
from dve.server.world_input import WORLD_LIMIT
from dve.sim import World
from dve.sim.errors import WorldFileError
from dve.sim.physics.backend import BackendChoice, choose_backend

#: How long shutdown waits for a periodic snapshot still being written.
SHUTDOWN_WRITE_WAIT_S = 1.0
#: Datagrams held between ticks before the oldest is dropped (counted).
CONTROL_QUEUE_LIMIT = 16384


class PidfileError(RuntimeError):
    """The pidfile names a process that is still running."""


def _write_pidfile(path: Path) -> None:
    try:
        old = int(path.read_text().strip())
    except (OSError, ValueError):
        old = None
    if old is not None and old != os.getpid():
        try:
            os.kill(old, 0)
        except ProcessLookupError:
            pass
        except PermissionError:
            raise PidfileError(f"{path}: process {old} is running") from None
        else:
            raise PidfileError(f"{path}: process {old} is running")
    temp = path.with_name(f".{path.name}.tmp")
    temp.write_text(f"{os.getpid()}\n")
    os.replace(temp, path)


def log_physics_backend(log: EventLog, choice: BackendChoice) -> None:
    """One line: a warning where OpenCL was asked for and cannot run (the server goes on
    with numpy), else the backend chosen, with what ``auto`` measured."""
    if choice.requested == "opencl" and choice.fallback is not None:
        log.warning("physics_backend_fallback", reason=choice.fallback, chosen=choice.name)
        return
    measured = {f"{name}_ms": round(ms, 3) for name, ms in choice.step_ms.items()}
    why = {} if choice.fallback is None else {"reason": choice.fallback}
    log.info("physics_backend", requested=choice.requested, chosen=choice.name,
             **measured, **why)


class Daemon:
    """One server process: builds the server, opens sockets, runs until a signal."""

    def __init__(self, settings: ServerSettings, log: EventLog, sockets: ListeningSockets,
                 reload_sources: Callable[[], ServerSettings] | None = None) -> None:
        self.settings = settings
        self.log = log
        self.reload_sources = reload_sources
        self.sockets = sockets  # bound first, by dve.server.start
        try:
            loaded, world_hash = load_server_world(settings.world)
            self.scope = SnapshotScope.of(loaded.world, world_hash, WORLD_LIMIT)
            folder = Path(settings.snapshot_dir) if settings.snapshot_dir else None
            first_sequence = 1
            if settings.restore and folder is not None:
                first_sequence = self._restore(loaded.world, folder)
            self.series = SnapshotSeries(folder) if folder is not None else None
            physics = choose_backend(settings.physics_backend, loaded.world,
                                     settings.tick_period, time.perf_counter)
            log_physics_backend(log, physics)
            self.server = Server(settings, loaded, world_hash, ServerMetrics(), first_sequence,
                                 physics.name)
        except BaseException:
            self.sockets.close()
            raise
        self.loop: TickLoop | None = None
        self._writing: asyncio.Future[Path] | None = None

    def _restore(self, world: World, folder: Path) -> int:
        """Apply the newest good snapshot to the world; the first event sequence number."""
        def skipped(path: Path, reason: str) -> None:
            self.log.warning("snapshot_skipped", path=str(path), reason=reason)

        restored = restore_latest(world, self.scope, folder, skipped)
        if restored is None:
            self.log.warning("restore_found_nothing", folder=str(folder),
                             detail="no snapshot file: starting from the world file")
            return 1
        self.log.info("restored", path=str(restored.path), simulation_time=restored.time,
                      bodies=restored.bodies, removed=restored.removed)
        return restored.sequences.get(SESSION_CHANNEL, 0) + 1

    def _snapshot(self, series: SnapshotSeries) -> tuple[str, bytes]:
        """The next snapshot's file name and bytes, taken between two ticks (consistent)."""
        stamp = series.next()
        server = self.server
        data = disk_snapshot(server.world, self.scope,
                             {SESSION_CHANNEL: server.events.last_sequence}, stamp)
        return stamp.name, data

    def write_snapshot(self) -> Path | None:
        series = self.series
        if series is None:
            return None
        path = write_atomic(series.folder, *self._snapshot(series), self.settings.snapshot_keep)
        self.server.metrics.disk_snapshots.inc()
        return path

    def _periodic_snapshot(self) -> Callable[[float], None]:
        """Every ``snapshot_interval``: the bytes are taken between two ticks (consistent),
        the write and fsync run in a thread so a slow disk never stalls the tick."""
        last = [time.monotonic()]
        series = self.series

        def written(future: asyncio.Future[Path]) -> None:
            exc = future.exception()
            if exc is None:
                self.server.metrics.disk_snapshots.inc()
                return
            self.server.metrics.reject("snapshot_write_failed")
            self.log.error("snapshot_write_failed", error=str(exc))

        def job(now: float) -> None:
            if series is None or now - last[0] < self.server.settings.snapshot_interval:
                return
            if self._writing is not None and not self._writing.done():
                return  # the previous write is still going: skip, never pile up
            last[0] = now
            name, data = self._snapshot(series)
            self._writing = asyncio.get_running_loop().run_in_executor(
                None, write_atomic, series.folder, name, data, self.settings.snapshot_keep)
            self._writing.add_done_callback(written)

        return job

    def reload(self) -> None:
        if self.reload_sources is None:
            return
        try:
            fresh = self.reload_sources()
        except ConfigError as exc:
            self.log.error("reload_failed", error=str(exc))
            return
        settings, changed = reloaded(self.server.settings, fresh)
        self.server.settings = self.settings = settings
        self.log.set_level(settings.log_level)
        for session in self.server.sessions:
            session.limit.retune(settings.rate_pdus, settings.rate_bytes)
        self.log.info("reloaded", changed=",".join(changed) or "nothing")

    async def serve(self) -> None:
        s = self.settings
        server = self.server
        control = await ControlPort.on(self.sockets.control, CONTROL_QUEUE_LIMIT)
        sender = await MulticastSender.open(MulticastConfig(
            group=s.group_base, port=s.port, interface=s.iface, ttl=s.ttl, allow_ttl=s.ttl > 0))
        service = LateJoinService(server.clients.late_join, server.metrics.reject)
        tcp = await asyncio.start_server(service.handle, sock=self.sockets.snapshots)
        stop_metrics = (await server.metrics.serve(s.iface, s.metrics_port, self.sockets.metrics)
                        if self.sockets.metrics is not None else None)
        handler = ControlHandler(server, RateLimitedLog(self.log), time.monotonic())
        self.loop = tick = TickLoop(server, control, sender, self.log, handler)
        tick.on_housekeeping.append(self._periodic_snapshot())
        running = asyncio.get_running_loop()
        for signum in (signal.SIGTERM, signal.SIGINT):
            running.add_signal_handler(signum, tick.stopping.set)
        running.add_signal_handler(signal.SIGHUP, self.reload)
        snapshot_port = tcp.sockets[0].getsockname()[1]
        server.world_url = f"tcp://{s.iface}:{snapshot_port}"
        server.event_source = "{}:{}".format(*sender.local_address)  # Welcome says it
        where = {"control": f"udp://{s.iface}:{control.local_address[1]}",
                 "session_group": f"{s.group_base}:{s.port}",
                 "snapshots": f"tcp://{s.iface}:{snapshot_port}",
                 "metrics": f"http://{s.iface}:{s.metrics_port}/metrics" if s.metrics_port
                 else "off"}
        print("dve server listening: " + ", ".join(f"{k} {v}" for k, v in where.items()),
              flush=True)
        self.log.info("started", world=server.loaded.name, entities=server.world.count,
                      tick_hz=s.tick_hz, **where)
        # the loaded world and everything made so far live as long as the server: out of
        # the collector's sight, its full collections no longer stall a tick by walking them
        gc.collect()
        gc.freeze()
        try:
            await tick.run()
        finally:
            started = time.monotonic()
            server.stop_freeze()
            await tick.send(server.take_pending())
            if self._writing is not None:
                await asyncio.wait([self._writing], timeout=SHUTDOWN_WRITE_WAIT_S)
            try:
                path = self.write_snapshot()
            except OSError as exc:
                self.log.error("final_snapshot_failed", error=str(exc))
                path = None
            tcp.close()
            await control.aclose()
            await sender.aclose()
            if stop_metrics is not None:
                await stop_metrics()
            self.log.info("stopped", snapshot=str(path) if path else "none",
                          event_sequence=server.events.last_sequence,
                          shutdown_ms=round((time.monotonic() - started) * 1e3, 1))


def run_bound(settings: ServerSettings, log: EventLog, sockets: ListeningSockets,
              reload_sources: Callable[[], ServerSettings]) -> int:
    """Load the world, run the server on the ``sockets`` already bound, return the exit
    code (:func:`dve.server.start.run` binds them before this module is even imported)."""
    pidfile = Path(settings.pidfile) if settings.pidfile else None
    try:
        daemon = Daemon(settings, log, sockets, reload_sources)
    except WorldFileError as exc:
        print(f"dve server: world error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except (EntityLimitError, SnapshotError, ConfigError) as exc:
        log.error("cannot_start", error=str(exc))
        return EXIT_CONFIG
    try:
        if pidfile is not None:
            _write_pidfile(pidfile)
    except PidfileError as exc:
        daemon.sockets.close()
        log.error("cannot_start", error=str(exc))
        return EXIT_CONFIG
    try:
        with asyncio.Runner(loop_factory=new_event_loop) as runner:
            runner.run(daemon.serve())
    except OSError as exc:
        log.error("failed", error=str(exc))
        return EXIT_FAILURE
    except Exception as exc:  # a bug: say so in the log, exit as a runtime failure
        log.error("crashed", error=repr(exc), traceback=traceback.format_exc())
        return EXIT_FAILURE
    finally:
        if pidfile is not None:
            pidfile.unlink(missing_ok=True)
    return EXIT_OK

"""``dve record``: join a server as a silent observer and write everything it multicasts.

The recorder joins like any client (Join → Welcome; the Welcome's group plan names the
groups), joins every group of the plan (or the grid groups of ``--cells``/``--region``) plus
the room pool and the session group, fetches the late-join snapshot as the start state,
and appends each datagram with its kernel receive time, source and destination group to a
``.dvr`` file (dve.protocol.session_file). Nothing is decoded on the way to disk: a
datagram costs one ``recvmsg`` and a few array appends, so the recorder keeps up with
100,000 PDUs a second. Chunks are flushed every ``flush_interval`` (≤ 1 s), so a SIGKILL
loses less than that; an index chunk is written every ``index_interval`` and at close.

A write error (disk full, a file size limit) ends the recording: the file is cut back to
its last whole chunk, which every reader accepts, and the error names what happened.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import struct
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dve.client.config import ClientConfig
from dve.client.errors import ClientError
from dve.client.group_sockets import raise_open_files_limit
from dve.client.joining import JoinAttempt
from dve.client.late_join import fetch_snapshot
from dve.client.membership import pool_of, room_pool_of
from dve.client.rejects import Rejects
from dve.client.session import Session
from dve.interest_mgmt.grid import GridSpec
from dve.protocol.batch import encode_entity_states
from dve.protocol.codec import AnyPdu, decode_datagram
from dve.protocol.errors import ProtocolError
from dve.protocol.extension import GroupPlan, WelcomePdu
from dve.protocol.session_file.format import (
    CHUNK_HEAD_SIZE,
    FLAG_UNICAST,
    INDEX_DTYPE,
    RECORD_BYTES,
    TRAILER_SIZE,
    SessionEncoder,
    SessionFileError,
    SessionHeader,
    StartState,
    ipv4_int,
    load_records,
)
from dve.protocol.session_file.scan import repaired
from dve.protocol.session_file.world_state import SessionState
from dve.protocol.transport import (
    MulticastConfig,
    TransportError,
    UdpEndpoint,
    join_group,
    new_event_loop,
    open_receive_socket,
)

# Linux socket options the socket module does not name on every build.
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_IP_PKTINFO = getattr(socket, "IP_PKTINFO", 8)
_SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
_ANCILLARY = socket.CMSG_SPACE(16) + socket.CMSG_SPACE(12) + socket.CMSG_SPACE(4)
_TIMESPEC = struct.Struct("=qq")
#: Datagrams read per readiness callback before the loop gets a turn.
DRAIN_BATCH = 512
#: A chunk is flushed early once this many bytes wait.
CHUNK_BYTES = 4 << 20


class RecordingError(ClientError):
    """The recording could not start or had to stop (write error, bad selection)."""


@dataclass(frozen=True)
class RecordOptions:
    """What ``dve record`` was asked to do."""

    output: Path
    config: ClientConfig = field(default_factory=ClientConfig)
    #: Grid cells (i, j) to record instead of the whole plan.
    cells: tuple[tuple[int, int], ...] = ()
    #: (xmin, ymin, xmax, ymax) metres: record the grid cells it covers.
    region: tuple[float, float, float, float] | None = None
    duration: float | None = None
    max_size: int | None = None
    rotate_size: int | None = None
    rotate_seconds: float | None = None
    flush_interval: float = 0.5
    index_interval: float = 10.0
    recv_buffer: int = 16 << 20
    name: str = "recorder"


@dataclass
class RecordStats:
    """How the recording went."""

    files: list[Path] = field(default_factory=list)
    records: int = 0
    bytes: int = 0
    #: Datagrams the kernel dropped because the recorder fell behind (SO_RXQ_OVFL).
    kernel_drops: int = 0
    #: Datagrams not recorded or not understood, by reason (``empty_datagram``, ...).
    rejects: Counter[str] = field(default_factory=Counter)
    groups: int = 0
    seconds: float = 0.0
    stopped: str = ""


def _bytes_needed(encoder: SessionEncoder, size: int) -> int:
    """The file's size once a datagram of ``size`` bytes is written and the file closed:
    pending records, their chunk frame, the final index (one entry more) and trailer."""
    index = CHUNK_HEAD_SIZE + 8 + INDEX_DTYPE.itemsize * (len(encoder.entries) + 2)
    return (encoder.written + encoder.pending_bytes + size + RECORD_BYTES
            + CHUNK_HEAD_SIZE + 8 + index + TRAILER_SIZE)


def part_path(output: Path, part: int) -> Path:
    """``SESSION.dvr`` as ``SESSION-001.dvr``, ``-002``, ... when rotating."""
    return output.with_name(f"{output.stem}-{part:03d}{output.suffix or '.dvr'}")


def selected_groups(plan: GroupPlan, config: ClientConfig, cells: tuple[tuple[int, int], ...],
                    region: tuple[float, float, float, float] | None) -> list[tuple[str, int]]:
    """The (group, port) pairs to join: session group, grid groups (all or the selected
    cells'), and the whole room pool (rooms are few; their groups do not follow cells)."""
    grid = pool_of(plan)
    picked = list(cells)
    if region is not None:
        xmin, ymin, xmax, ymax = region
        if xmin > xmax or ymin > ymax:
            raise RecordingError(f"region {region} has min above max")
        spec = GridSpec(plan.cell_size)
        (i0, j0), (i1, j1) = spec.cells_of(np.array([[xmin, ymin], [xmax, ymax]])).tolist()
        picked += [(i, j) for i in range(i0, i1 + 1) for j in range(j0, j1 + 1)]
    if picked:
        groups = np.unique(grid.group_of_cells(np.array(picked, np.int64)))
    else:
        groups = np.arange(grid.size)
    rooms = room_pool_of(plan)
    pairs = [(config.session_group, config.session_port)]
    pairs += [grid.endpoint(int(g)) for g in groups.tolist()]
    pairs += [rooms.endpoint(g) for g in range(rooms.size)]
    return list(dict.fromkeys(pairs))


class GroupTap:
    """One receive socket per group, bound to its group (unicast to the port never reaches
    them, as with every client's group sockets), read with recvmsg in batches.

    Each datagram's destination group comes from IP_PKTINFO, its receive time from the
    kernel (SO_TIMESTAMPNS) and the socket's drop count from SO_RXQ_OVFL.
    """

    def __init__(self, interface: str, recv_buffer: int) -> None:
        self.interface = interface
        self.recv_buffer = recv_buffer
        self.sockets: list[tuple[socket.socket, int]] = []
        self._drops: dict[int, int] = {}

    def join_all(self, pairs: list[tuple[str, int]]) -> None:
        raise_open_files_limit(len(pairs))
        for group, port in pairs:
            sock = self._open(group, port)
            self.sockets.append((sock, port))
            join_group(sock, group, self.interface)

    def _open(self, group: str, port: int) -> socket.socket:
        sock = open_receive_socket(MulticastConfig(group=group, port=port,
                                                   interface=self.interface,
                                                   recv_buffer=min(self.recv_buffer, 4 << 20)),
                                   bind_group=True)
        with contextlib.suppress(OSError):  # root may exceed net.core.rmem_max
            sock.setsockopt(socket.SOL_SOCKET, _SO_RCVBUFFORCE, self.recv_buffer)
        for level, option in ((socket.SOL_SOCKET, _SO_TIMESTAMPNS),
                              (socket.IPPROTO_IP, _IP_PKTINFO),
                              (socket.SOL_SOCKET, _SO_RXQ_OVFL)):
            sock.setsockopt(level, option, 1)
        return sock

    def drain(self, sock: socket.socket, port: int, start_ns: int,
              add: Callable[..., None]) -> int:
        """Read what is queued (at most DRAIN_BATCH) and hand each datagram to ``add``."""
        fileno = sock.fileno()
        count = 0
        addresses: dict[str, int] = {}
        for _ in range(DRAIN_BATCH):
            try:
                data, ancillary, _flags, source = sock.recvmsg(65535, _ANCILLARY)
            except (BlockingIOError, InterruptedError):
                break
            received, group = 0, 0
            for level, kind, value in ancillary:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                    seconds, nanos = _TIMESPEC.unpack_from(value)
                    received = seconds * 1_000_000_000 + nanos
                elif level == socket.IPPROTO_IP and kind == _IP_PKTINFO:
                    group = int.from_bytes(value[8:12], "big")
                elif kind == _SO_RXQ_OVFL:
                    self._drops[fileno] = int.from_bytes(value[:4], sys.byteorder)
            host, source_port = source[0], source[1]
            address = addresses.get(host)
            if address is None:
                address = addresses[host] = ipv4_int(host)
            add(received - start_ns if received else time.time_ns() - start_ns, address,
                source_port, group, port, data)
            count += 1
        return count

    @property
    def kernel_drops(self) -> int:
        return sum(self._drops.values())

    def close(self) -> None:
        for sock, _ in self.sockets:
            sock.close()
        self.sockets.clear()


class SessionSink:
    """One open .dvr file: writes what the encoder produces, cuts back on failure."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.encoder = SessionEncoder()
        self.good = 0  # bytes on disk that end on a whole chunk
        try:
            self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as exc:
            raise RecordingError(f"cannot create {path}: {exc.strerror}") from exc

    def write(self, data: bytes) -> None:
        """Write whole; on failure cut the file back to its last whole chunk and raise."""
        if not data:
            return
        view = memoryview(data)
        try:
            while view:
                view = view[os.write(self.fd, view):]
        except OSError as exc:
            with contextlib.suppress(OSError):
                os.ftruncate(self.fd, self.good)
            raise RecordingError(
                f"cannot write {self.path}: {exc.strerror or exc}; recording stopped, the file "
                f"keeps {self.good} bytes of whole chunks (`dve record --repair` re-indexes it)"
            ) from exc
        self.good += len(data)

    def close(self, finish: bool = True) -> None:
        try:
            if finish:
                self.write(self.encoder.close())
            os.fsync(self.fd)
        finally:
            os.close(self.fd)


class Recorder:
    """One recording; :meth:`run` returns its stats when it ends (duration, size, signal)."""

    def __init__(self, options: RecordOptions, out: Callable[[str], None] = print) -> None:
        self.options = options
        self.out = out
        self.stats = RecordStats()
        self.rejects = Rejects(self.stats.rejects)
        self.session = Session(options.name, wants_avatar=False, multicast=True,
                               secret=options.config.secret)
        self.stopping = asyncio.Event()
        self.tap = GroupTap(options.config.interface, options.recv_buffer)
        self.sink: SessionSink | None = None
        self.state: SessionState | None = None
        self.header: SessionHeader | None = None
        self.start_ns = 0
        self._part_started = 0.0
        self._failure: RecordingError | None = None
        self._full = False  # --max-size reached: later datagrams are not kept
        self._control: UdpEndpoint | None = None
        self._joining: JoinAttempt | None = None

    @property
    def rotating(self) -> bool:
        return bool(self.options.rotate_size or self.options.rotate_seconds)

    async def run(self) -> RecordStats:
        loop = asyncio.get_running_loop()
        opts = self.options
        started = time.monotonic()
        try:
            self._control = await UdpEndpoint.open(0, opts.config.interface)
            pump = loop.create_task(self._pump())
            welcome = await self._join()
            pairs = selected_groups(welcome.group_plan, opts.config, opts.cells, opts.region)
            self.start_ns = time.time_ns()
            self.sink = SessionSink(self._path(1))
            self.tap.join_all(pairs)
            self.stats.groups = len(pairs)
            self.out(f"recording {len(pairs)} groups from {opts.config.server_host}:"
                     f"{opts.config.control_port} to {self.sink.path}")
            for sock, port in self.tap.sockets:
                loop.add_reader(sock.fileno(), self._readable, sock, port)
            snapshot = await fetch_snapshot(welcome.world_url, self.session.snapshot_request(),
                                            opts.config.snapshot_timeout)
            start = StartState(snapshot.simulation_time, snapshot.channels, snapshot.owners,
                               encode_entity_states(snapshot.states))
            exercise = int(snapshot.states.exercise_id[0]) if len(snapshot.states) else 1
            self.header = SessionHeader(
                exercise=exercise, group_plan=welcome.group_plan,
                world_hash=welcome.world_hash, start_time_ns=self.start_ns,
                session_group=opts.config.session_group,
                session_port=opts.config.session_port,
                room_pool=room_pool_of(welcome.group_plan).network,
                start_state=start, source=f"{opts.config.server_host}:{opts.config.control_port}",
                part=1 if self.rotating else 0)
            if self.rotating:
                self.state = SessionState(start)
            self.sink.write(self.sink.encoder.start(self.header))
            self._keep_within_max_size()
            self._part_started = time.monotonic()
            await self._upkeep(welcome, started)
            pump.cancel()
        except RecordingError as exc:
            self._failure = exc
        finally:
            await self._finish()
        self.stats.seconds = time.monotonic() - started
        if self._failure is not None:
            raise self._failure
        return self.stats

    def _keep_within_max_size(self) -> None:
        """Datagrams that came while the snapshot was fetched were buffered before the
        size check could know the header's size: with ``--max-size`` the newest of them
        that no longer fit are dropped (counted) and the recording stops at its bound."""
        limit, sink = self.options.max_size, self.sink
        if not limit or sink is None:
            return
        encoder = sink.encoder
        dropped = 0
        while encoder.pending and _bytes_needed(encoder, 0) > limit:
            encoder.drop_newest()
            dropped += 1
        if dropped:
            self.rejects.reject("over_size_limit", count=dropped)
            self._full = True
            self.stats.stopped = f"size limit {limit} bytes"
            self.stopping.set()

    def _path(self, part: int) -> Path:
        return part_path(self.options.output, part) if self.rotating else self.options.output

    # ---------------------------------------------------------------- joining
    async def _join(self) -> WelcomePdu:
        config = self.options.config
        control = self._control
        assert control is not None
        address = config.control_address
        self._joining = JoinAttempt(self.session)
        return await self._joining.run(lambda datagram: control.send([datagram], address),
                                       address, config.join_timeout, config.join_retry,
                                       time.monotonic)

    async def _pump(self) -> None:
        """Control replies: Welcome and heartbeat echoes (recorded, flagged unicast)."""
        assert self._control is not None
        local = ipv4_int(self._control.local_address[0]), self._control.local_address[1]
        server = self.options.config.control_address
        while True:
            try:
                data, sender = await self._control.recv()
            except TransportError:
                if self._control.closed:
                    return
                continue
            if sender != server:
                continue
            if self.sink is not None and data:
                self._add(time.time_ns() - self.start_ns, ipv4_int(sender[0]), sender[1],
                          local[0], local[1], data, FLAG_UNICAST)
            pdus = self._decode_reply(data)
            if pdus is None:
                continue
            now = time.monotonic()
            for pdu in pdus:
                if self._joining is not None:
                    self._joining.take(pdu, now)  # its Welcome or JoinChallenge

    def _decode_reply(self, data: bytes) -> list[AnyPdu] | None:
        """A control reply's PDUs, or None (counted) when it does not decode."""
        try:
            return decode_datagram(data)
        except ProtocolError as exc:
            self.rejects.counts[f"malformed_{exc.reason}"] += 1
        except Exception as exc:  # whatever else it raises: one counted reject
            self.rejects.unexpected(exc, where="control")
        return None

    # ---------------------------------------------------------------- recording
    def _readable(self, sock: socket.socket, port: int) -> None:
        if self.sink is None:
            return
        self._drain(sock, port)
        self.stats.kernel_drops = self.tap.kernel_drops

    def _drain(self, sock: socket.socket, port: int) -> int:
        """One batch from a group socket (how many were read). This runs as an event-loop
        callback, where an exception would only print a traceback and lose the rest of
        the batch: whatever one datagram raises is one counted reject instead (the ones
        after it are read on the next call)."""
        try:
            return self.tap.drain(sock, port, self.start_ns, self._add)
        except RecordingError as exc:  # a rotation that could not start its next file
            self._failure = self._failure or exc
            self.stats.stopped = self.stats.stopped or "write error"
            self.stopping.set()
        except Exception as exc:
            self.rejects.unexpected(exc, where="group")
        return 1

    def _add(self, time_ns: int, src: int, src_port: int, dst: int, dst_port: int,
             data: bytes, flags: int = 0) -> None:
        sink = self.sink
        if sink is None or self._failure is not None or self._full:
            return
        if not data:  # a .dvr record holds 1..65535 bytes; an empty datagram carries nothing
            self.rejects.reject("empty_datagram",
                                source=f"{socket.inet_ntoa(src.to_bytes(4, 'big'))}:{src_port}")
            return
        opts = self.options
        if (opts.max_size or opts.rotate_size) and sink.encoder.header is not None:
            need = _bytes_needed(sink.encoder, len(data))
            if opts.rotate_size and need > opts.rotate_size and sink.encoder.records:
                self._flush()
                self._rotate()
                sink = self.sink
                need = _bytes_needed(sink.encoder, len(data))
            if opts.max_size and need > opts.max_size:
                self._flush()
                self._full = True
                self.stats.stopped = f"size limit {opts.max_size} bytes"
                self.stopping.set()
                return
        sink.encoder.add(time_ns, src, src_port, dst, dst_port, data, flags)
        self.stats.records += 1
        if sink.encoder.pending_bytes >= CHUNK_BYTES:
            self._flush()

    def _flush(self) -> None:
        """Write the pending chunk (and follow the state for the next part's start)."""
        sink = self.sink
        if sink is None or sink.encoder.header is None or self._failure is not None:
            return
        try:
            data = sink.encoder.flush()
            sink.write(data)
            self.stats.bytes = sink.good
            if self.state is not None and data:
                self.state.update(load_records(data, 0))
        except RecordingError as exc:
            self._failure = exc
            self.stats.stopped = "write error"
            self.stopping.set()

    def _rotate(self) -> None:
        sink, header, state = self.sink, self.header, self.state
        assert sink is not None and header is not None and state is not None
        sink.close()
        self.stats.files.append(sink.path)
        elapsed = (time.time_ns() - header.start_time_ns) / 1e9
        base = header.start_state.simulation_time if header.start_state else 0.0
        now_ns = time.time_ns()
        self.header = header = SessionHeader(
            exercise=header.exercise, group_plan=header.group_plan,
            world_hash=header.world_hash, start_time_ns=now_ns,
            session_group=header.session_group, session_port=header.session_port,
            room_pool=header.room_pool, start_state=state.start_state(base + elapsed),
            source=header.source, part=header.part + 1)
        self.start_ns = now_ns
        self.sink = SessionSink(self._path(header.part))
        self.sink.write(self.sink.encoder.start(header))
        self.out(f"rotated to {self.sink.path}")
        self._part_started = time.monotonic()

    async def _upkeep(self, welcome: WelcomePdu, started: float) -> None:
        opts = self.options
        next_heartbeat = next_index = time.monotonic()
        while not self.stopping.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.stopping.wait(), opts.flush_interval)
            now = time.monotonic()
            self._flush()
            if self._failure is not None:
                return
            if opts.duration is not None and now - started >= opts.duration:
                self.stats.stopped = self.stats.stopped or f"duration {opts.duration:g} s"
                return
            if opts.rotate_seconds and now - self._part_started >= opts.rotate_seconds:
                self._rotate()
            if now >= next_index + opts.index_interval:
                next_index = now
                try:
                    assert self.sink is not None
                    self.sink.write(self.sink.encoder.index())
                except RecordingError as exc:
                    self._failure = exc
                    return
            if now >= next_heartbeat and self._control is not None:
                next_heartbeat = now + welcome.heartbeat_interval
                with contextlib.suppress(TransportError):
                    await self._control.send([self.session.heartbeat_datagram(now)],
                                             opts.config.control_address)

    async def _finish(self) -> None:
        loop = asyncio.get_running_loop()
        for sock, _ in self.tap.sockets:
            loop.remove_reader(sock.fileno())
        sink = self.sink
        if sink is not None:
            # what is still queued in the kernel belongs to the recording (bounded in time,
            # since a flood would refill the queues forever)
            deadline = time.monotonic() + 0.5
            for sock, port in self.tap.sockets:
                while self._drain(sock, port) and time.monotonic() < deadline:
                    pass
            try:
                sink.close(finish=self._failure is None and sink.encoder.header is not None)
            except (RecordingError, OSError) as exc:
                self._failure = self._failure or RecordingError(str(exc))
            if sink.good:
                self.stats.files.append(sink.path)
            else:  # failed before the header (no snapshot): leave no empty file behind
                sink.path.unlink(missing_ok=True)
            self.stats.bytes = sink.good
        self.tap.close()
        if self._control is not None:
            if self.session.joined:
                with contextlib.suppress(OSError, ClientError):
                    await self._control.send([self.session.leave_datagram("recorder done")],
                                             self.options.config.control_address)
            await self._control.aclose()


def repair(path: Path) -> tuple[int, list[str]]:
    """Rewrite ``path`` with every readable chunk and a fresh index; (records, warnings)."""
    try:
        with open(path, "rb") as handle:
            size = os.fstat(handle.fileno()).st_size
            if size == 0:
                raise RecordingError(f"{path} is empty")
            # Whole bytes, not an mmap: a scan error's traceback holds views into the
            # data, and an mmap cannot close while they live (BufferError).
            fixed, found = repaired(handle.read())
    except SessionFileError as exc:
        raise RecordingError(f"{path}: {exc}") from exc
    except OSError as exc:
        raise RecordingError(f"cannot read {path}: {exc.strerror}") from exc
    temp = path.with_name(f".{path.name}.repair")
    try:
        temp.write_bytes(fixed)
        os.replace(temp, path)
    except OSError as exc:
        temp.unlink(missing_ok=True)
        raise RecordingError(f"cannot rewrite {path}: {exc.strerror}") from exc
    return found.records, found.warnings()


def run_record(options: RecordOptions, out: Callable[[str], None] = print) -> RecordStats:
    """``dve record``'s main: SIGINT/SIGTERM end the recording cleanly."""
    async def main() -> RecordStats:
        recorder = Recorder(options, out)
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(signum, recorder.stopping.set)
        progress = loop.create_task(_progress(recorder))
        try:
            return await recorder.run()
        finally:
            progress.cancel()

    with asyncio.Runner(loop_factory=new_event_loop) as runner:
        return runner.run(main())


async def _progress(recorder: Recorder) -> None:
    """A live line (records, size, rate, drops) on a terminal; nothing otherwise."""
    if not sys.stderr.isatty():
        return
    from rich.console import Console
    from rich.live import Live

    console = Console(stderr=True)
    last_records, last_time = 0, time.monotonic()
    with Live(console=console, refresh_per_second=4, transient=True) as live:
        while True:
            await asyncio.sleep(0.5)
            now = time.monotonic()
            stats = recorder.stats
            rate = (stats.records - last_records) / max(1e-9, now - last_time)
            last_records, last_time = stats.records, now
            live.update(f"recording {recorder.options.output}: {stats.records} datagrams, "
                        f"{stats.bytes / 1e6:.1f} MB, {rate:,.0f}/s, "
                        f"{stats.groups} groups, kernel drops {stats.kernel_drops}")



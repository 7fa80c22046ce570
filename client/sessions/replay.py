"""``dve replay``: a recorded session (``.dvr``) or a DIS capture (pcap/pcapng) happening again.

Datagrams are re-emitted, bytes as recorded, to their multicast groups (or one unicast
destination) with their original timing scaled by ``speed``; exercise ids and DIS
timestamps are rewritten in place, a whole batch at a time (numpy over the byte offsets
the length fields give). PDU types the codec does not know pass through: their bodies are
sent byte for byte, and only the common DIS header is rewritten like every other PDU's
(so ``--exercise`` moves the whole stream, foreign PDUs included).

A replay also stands in for the server: :class:`ReplayServer` answers Join, Heartbeat,
Leave, Nack and StatusRequest on the control port and serves the late-join snapshot
from the recorded start state plus every Entity State and event replayed so far, so
``dve client`` observers (and the viewer) treat it like a live server. A seek (either way)
or a loop multicasts Stop/Freeze, which makes clients rejoin and fetch the world as it is
at the new position.

Public API (the viewer drives it): ``Replayer(source, options)``, ``await run()``,
``pause()``, ``resume()``, ``seek(seconds)``, ``set_speed(factor)``, ``position``,
``duration``, ``paused``, ``speed``, ``stats`` and ``entity_states_at(seconds)``.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import functools
import math
import mmap
import os
import re
import signal
import socket
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from dve.client.errors import ClientError
from dve.client.rejects import Rejects
from dve.protocol.batch import ESPDU_SIZE, EntityStateBatch, decode_entity_states
from dve.protocol.enums import StopFreezeReason
from dve.protocol.errors import CaptureError
from dve.protocol.extension import (
    EXTENSION_FAMILY,
    AuthTrailerPdu,
    GroupPlan,
    HeartbeatPdu,
    InterestPdu,
    JoinPdu,
    LeavePdu,
    NackPdu,
    StatusReportPdu,
    StatusRequestPdu,
    WelcomePdu,
)
from dve.protocol.group_auth import TRAILER_SIZE
from dve.protocol.header import PduHeader, dis_timestamp, dis_timestamps
from dve.protocol.late_join_request import TOKEN_SIZE
from dve.protocol.lenient import Leniency
from dve.protocol.lenient_index import lenient_index
from dve.protocol.pcap import is_capture, read_udp_payloads
from dve.protocol.pdus import StopFreezePdu
from dve.protocol.records import EntityId
from dve.protocol.session.auth import RateLimit
from dve.protocol.session.keys import owner_rows
from dve.protocol.session.late_join import LateJoinHeader, late_join_frames
from dve.protocol.session.nack import MappedWindow, answer_nack
from dve.protocol.session.receive import Anonymous, ControlReceiver, Rejected
from dve.protocol.session_file import (
    FILE_MAGIC,
    FLAG_UNICAST,
    INDEX_DTYPE,
    DamagedChunk,
    PduIndex,
    RecordChunk,
    SessionFileError,
    SessionHeader,
    SessionState,
    chunk_from_datagrams,
    entity_state_starts,
    event_records,
    gather,
    index_pdus,
    ipv4_int,
    ipv4_str,
    latest_rows,
    load_records,
    scan,
)
from dve.protocol.transport import (
    DIS_PORT,
    LOCAL_SCOPE,
    MulticastConfig,
    check_interface,
    new_event_loop,
    open_send_socket,
    open_unicast_socket,
)
from dve.server.control_port import ControlPort
from dve.server.late_join import LateJoinService
from dve.server.sessions import Session, SessionTable

#: Wake this long before a send is due and spin the rest (the loop's timer is ms-coarse).
SPIN_S = 0.0015
#: A wait at least this long may first prepare the next chunk.
IDLE_S = 0.02
#: Records per in-memory chunk of a capture.
CAPTURE_CHUNK = 4096
#: A replay's sessions: the server's defaults (docs/SESSION_PROTOCOL.md, "Limits").
SESSION_TIMEOUT_S = 12.0
SESSION_PDUS_PER_S = 600.0
SESSION_BYTES_PER_S = 512_000.0
#: Stop/Freeze reason for "the replay jumped": a recess (clients rejoin either way).
STOP_REASON_RESTART = StopFreezeReason.RECESS
_ADDRESS = re.compile(r"^\d{1,3}(\.\d{1,3}){3}:\d{1,5}$")


class ReplayError(ClientError):
    """A source that cannot be replayed, or options that do not fit it."""


# ------------------------------------------------------------------------------ sources


class SessionSource:
    """Record chunks of a ``.dvr`` file (mmap'd) or of a capture read into memory."""

    def __init__(self, header: SessionHeader, chunks: np.ndarray, warnings: list[str],
                 loader: Callable[[int], RecordChunk], name: str) -> None:
        self.header = header
        self.chunks = chunks
        self.warnings = warnings
        self._loader = loader
        self.name = name
        #: Chunks that failed their check (each reported once).
        self.damaged: set[int] = set()

    @property
    def duration_ns(self) -> int:
        return int(self.chunks["last_ns"].max()) if len(self.chunks) else 0

    def readable(self, i: int, warn: Callable[[str], None]) -> RecordChunk | None:
        """Chunk ``i``, or None (reported through ``warn`` the first time) if damaged."""
        try:
            return self._loader(i)
        except DamagedChunk as exc:
            if i not in self.damaged:
                self.damaged.add(i)
                warn(f"skipped damaged chunk: {exc}")
            return None

    def each(self, warn: Callable[[str], None]) -> Iterator[RecordChunk]:
        """Every readable chunk in time order."""
        for i in range(len(self.chunks)):
            chunk = self.readable(i, warn)
            if chunk is not None:
                yield chunk

    def chunk_at(self, time_ns: int) -> int:
        """The first chunk that may hold records at or after ``time_ns``."""
        return int(np.searchsorted(self.chunks["last_ns"], time_ns, side="left"))


def open_source(path: str | Path, port: int | None = None,
                session_group: str = "239.255.0.1") -> SessionSource:
    """A ``.dvr`` session or a pcap/pcapng capture (its UDP datagrams to ``port``,
    default 3000), told apart by their first bytes."""
    path = Path(path)
    try:
        with open(path, "rb") as handle:
            head = handle.read(16)
            if head.startswith(FILE_MAGIC):
                data = mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ)
                return _dvr_source(path, data)
    except OSError as exc:
        raise ReplayError(f"cannot read {path}: {exc.strerror}") from exc
    except SessionFileError as exc:
        raise ReplayError(f"{path}: {exc}") from exc
    if is_capture(head):
        return capture_source(path, DIS_PORT if port is None else port, session_group)
    raise ReplayError(f"{path} is neither a dve session (.dvr) nor a pcap/pcapng capture")


def _dvr_source(path: Path, data: mmap.mmap) -> SessionSource:
    found = scan(data)
    offsets = found.chunks["offset"].tolist()
    # scan sorts nothing: chunks are in file order, which is time order per writer
    order = np.argsort(found.chunks["first_ns"], kind="stable")
    chunks = found.chunks[order]
    offsets = [offsets[i] for i in order.tolist()]
    return SessionSource(found.header, chunks, found.warnings(),
                         lambda i: load_records(data, offsets[i]), str(path))


def capture_source(path: Path, port: int, session_group: str) -> SessionSource:
    """A capture's UDP datagrams to ``port`` as in-memory chunks; destinations outside
    239.255.0.0/16 (unicast captures, other scopes) go to the session group."""
    try:
        result = read_udp_payloads(path.read_bytes())
    except CaptureError as exc:
        raise ReplayError(f"{path}: {exc}") from exc
    except OSError as exc:
        raise ReplayError(f"cannot read {path}: {exc.strerror}") from exc
    picked = [r for r in result.records
              if r.dst_port == port and r.payload and ":" not in r.src and ":" not in r.dst]
    if not picked:
        raise ReplayError(f"{path}: no IPv4 UDP datagrams to port {port} (try --port)")
    warnings = [f"capture damaged: {result.error}"] if result.error else []
    stamps = [r.timestamp for r in picked if r.timestamp is not None]
    first = min(stamps) if stamps else 0.0
    group = ipv4_int(session_group)
    rows = []
    last = 0
    for r in picked:
        t_ns = round((r.timestamp - first) * 1e9) if r.timestamp is not None else last
        last = t_ns
        dst = ipv4_int(r.dst)
        if not _in_scope(dst):
            dst = group
        rows.append((t_ns, ipv4_int(r.src), r.src_port, dst, DIS_PORT, r.payload[:65535], 0))
    rows.sort(key=lambda row: row[0])
    chunks = [chunk_from_datagrams(rows[i:i + CAPTURE_CHUNK])
              for i in range(0, len(rows), CAPTURE_CHUNK)]
    index = np.array([(int(c.time_ns[0]), int(c.time_ns[-1]), 0, len(c)) for c in chunks],
                     INDEX_DTYPE)
    header = SessionHeader(exercise=1, group_plan=GroupPlan(25.0, "239.255.1.0/24", 256,
                                                            DIS_PORT),
                           world_hash="", start_time_ns=round(first * 1e9),
                           session_group=session_group, source=str(path))
    return SessionSource(header, index, warnings, chunks.__getitem__, str(path))


def _in_scope(address: int) -> bool:
    """Inside 239.255.0.0/16, where dve's groups live (and where replays may send)."""
    return address >> 16 == int(LOCAL_SCOPE.network_address) >> 16


# ------------------------------------------------------------------------------ options


@dataclass(frozen=True)
class ReplayOptions:
    """How to replay. ``speed`` is a factor (0.1 .. 1000) or ``math.inf`` for as fast as
    possible; ``start``/``end`` are seconds from the session's start."""

    speed: float = 1.0
    start: float = 0.0
    end: float | None = None
    loop: bool = False
    exercise: int | None = None
    #: Send every datagram to this (address, port) instead of its multicast group.
    destination: tuple[str, int] | None = None
    #: The capture's UDP port that carries DIS (pcap sources only).
    port: int | None = None
    interface: str = "127.0.0.1"
    rewrite_timestamps: bool = True
    #: Answer Join and serve snapshots like a server (needs the control/snapshot ports).
    serve: bool = True
    #: At the end, stay (paused) for a seek instead of returning: what a viewer wants.
    hold_at_end: bool = False
    control_port: int = 3001
    snapshot_port: int = 3002
    keyboard: bool = False
    progress: bool = False

    def __post_init__(self) -> None:
        if not (0.1 <= self.speed <= 1000.0 or self.speed == math.inf):
            raise ReplayError(f"speed {self.speed} outside 0.1 .. 1000 (or max)")
        if self.start < 0 or (self.end is not None and self.end < self.start):
            raise ReplayError(f"replay window {self.start} .. {self.end} s is empty")
        if self.exercise is not None and not 0 <= self.exercise <= 255:
            raise ReplayError(f"exercise {self.exercise} outside 0..255")


def parse_speed(text: str) -> float:
    """``1``, ``0.5``, ``10x`` or ``max``."""
    text = text.strip().lower()
    if text in ("max", "inf"):
        return math.inf
    text = text.removesuffix("x")
    try:
        return float(text)
    except ValueError:
        raise ReplayError(f"speed {text!r} is not a number or 'max'") from None


def is_destination(text: str) -> bool:
    """True for ``A.B.C.D:PORT`` (a unicast destination), False for a time."""
    return bool(_ADDRESS.match(text.strip()))


def parse_time(text: str, start_time: float) -> float:
    """Seconds from a session's start for ``12.5`` (seconds), ``HH:MM:SS[.f]`` (UTC wall
    clock on the recording's first day) or an ISO 8601 date-time (UTC unless it says)."""
    text = text.strip()
    with contextlib.suppress(ValueError):
        return float(text)
    begin = dt.datetime.fromtimestamp(start_time, dt.UTC)
    try:
        if "T" in text or "-" in text:
            moment = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
            if moment.tzinfo is None:
                moment = moment.replace(tzinfo=dt.UTC)
        else:
            clock = dt.time.fromisoformat(text)
            moment = dt.datetime.combine(begin.date(), clock, dt.UTC)
    except ValueError:
        raise ReplayError(f"time {text!r} is not seconds, HH:MM:SS or an ISO date-time") \
            from None
    return max(0.0, moment.timestamp() - start_time)


@dataclass
class ReplayStats:
    """What a replay sent."""

    records: int = 0
    pdus: int = 0
    bytes: int = 0
    unicast_skipped: int = 0
    damaged_chunks: int = 0
    loops: int = 0
    late_joins: int = 0
    wall_seconds: float = 0.0
    warnings: list[str] = field(default_factory=list)
    #: What reading other software's datagrams forgave (:mod:`dve.protocol.lenient`);
    #: the datagrams still go out byte for byte as recorded.
    leniency: Leniency = field(default_factory=Leniency)

    @property
    def pdus_per_second(self) -> float:
        return self.pdus / self.wall_seconds if self.wall_seconds > 0 else 0.0


# ------------------------------------------------------------------------------ sending


@dataclass
class _Batch:
    """The records of one chunk chosen for sending, ready to go out."""

    chunk: RecordChunk  # own, writable payload
    times: np.ndarray  # (n,) int64 ns
    starts: list[int]
    ends: list[int]
    addresses: list[tuple[str, int]]
    pdu_record: np.ndarray  # per PDU: its record
    pdu_start: np.ndarray
    pdu_count: np.ndarray  # per record
    state_keys: np.ndarray  # the chunk's 144-byte Entity State PDUs: keys, offsets, records
    state_starts: np.ndarray
    state_record: np.ndarray
    events: np.ndarray  # records that are sequenced events


class Replayer:
    """One replay of a source; drive it with the methods below while :meth:`run` runs."""

    def __init__(self, source: str | Path, options: ReplayOptions | None = None,
                 out: Callable[[str], None] | None = None) -> None:
        self.options = options or ReplayOptions()
        self.source = open_source(source, self.options.port)
        self.header = self.source.header
        self.out = out or (lambda line: None)
        self.stats = ReplayStats(warnings=list(self.source.warnings))
        self.state = SessionState(self.header.start_state)
        #: Kept event datagrams by (channel, sequence), for Nack answers.
        self.events: dict[tuple[int, int], bytes] = {}
        self._speed = self.options.speed
        self._paused = False
        self._anchor_pos = self._start_ns
        self._anchor_clock = time.perf_counter()
        self._seek_to: int | None = None
        self._changed = asyncio.Event()
        self._sock: socket.socket | None = None
        self._targets: dict[int, tuple[str, int]] = {}  # packed group and port
        #: True once :meth:`run` has returned (the viewer polls it).
        self.done = False
        self.server: ReplayServer | None = None
        self._quit = False
        self._last_sent = 0  # session time of the newest record sent
        self._idle: Callable[[], object] | None = None  # work for a long wait
        if self.source.duration_ns and self._start_ns > self.source.duration_ns:
            raise ReplayError(f"--from {self.options.start:g} s is past the end "
                              f"({self.duration:.3f} s)")

    # ---------------------------------------------------------------- public controls
    @property
    def duration(self) -> float:
        """Seconds from the session's start to its last record."""
        return self.source.duration_ns / 1e9

    @property
    def position(self) -> float:
        """Seconds from the session's start that the replay has reached."""
        return min(self._position_ns(), self._end_ns) / 1e9

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def speed(self) -> float:
        return self._speed

    def pause(self) -> None:
        if not self._paused:
            self._anchor(min(self._position_ns(), self._end_ns))
            self._paused = True
            self._changed.set()

    def resume(self) -> None:
        if self._paused:
            self._paused = False
            self._anchor(self._anchor_pos)
            self._changed.set()

    def toggle(self) -> None:
        self.resume() if self._paused else self.pause()

    def seek(self, seconds: float) -> None:
        """Jump to ``seconds`` from the start (clamped to the replay window)."""
        target = min(max(round(seconds * 1e9), self._start_ns), self._end_ns)
        self._seek_to = target
        self._anchor(target)
        self._changed.set()

    def set_speed(self, factor: float) -> None:
        """A new speed factor (0.1 .. 1000, or math.inf), from the current position."""
        ReplayOptions(speed=factor)  # validates
        self._anchor(self._position_ns())
        self._speed = factor
        self._changed.set()

    def entity_states_at(self, seconds: float) -> EntityStateBatch:
        """Every entity's last Entity State at ``seconds`` (start state plus the recorded
        states up to then), for a late joiner or a viewer's scrubbing."""
        _, rows = self.state_at(round(seconds * 1e9)).entity_rows()
        return decode_entity_states(rows.tobytes())

    def state_at(self, time_ns: int) -> SessionState:
        """The session state after every record up to ``time_ns`` (scans from the start)."""
        state = SessionState(self.header.start_state)
        last = self.source.chunk_at(time_ns + 1)
        for i in range(min(last + 1, len(self.source.chunks))):
            if int(self.source.chunks["first_ns"][i]) > time_ns:
                break
            chunk = self._load(i)
            if chunk is None:
                continue
            keep = (chunk.time_ns.astype(np.int64) <= time_ns) & (chunk.flags & FLAG_UNICAST == 0)
            state.update(chunk.take(keep) if not keep.all() else chunk)
        return state

    # ---------------------------------------------------------------- the run
    async def run(self) -> ReplayStats:
        """Replay the window (looping if asked) and return what was sent."""
        opts = self.options
        self._sock = self._open_socket()
        began = time.perf_counter()
        stack = contextlib.AsyncExitStack()
        progress: asyncio.Task[None] | None = None
        try:
            if opts.serve:
                self.server = await stack.enter_async_context(ReplayServer.serving(self))
            if opts.keyboard and sys.stdin.isatty():
                stack.enter_context(_keyboard(self))
            if opts.progress:
                progress = asyncio.get_running_loop().create_task(self._progress())
            if self._start_ns:
                self.state = self.state_at(self._start_ns - 1)
            self._anchor(self._start_ns)
            while True:
                await self._play()
                if self._quit:
                    break
                if self._seek_to is None and opts.loop:
                    self.stats.loops += 1
                    self._restart(self._start_ns)
                    continue
                if self._seek_to is None and not opts.hold_at_end:
                    break
                await self._held()
        finally:
            if progress is not None:
                progress.cancel()
            self.done = True
            self.stats.wall_seconds = time.perf_counter() - began
            await stack.aclose()
            self._sock.close()
        return self.stats

    async def _held(self) -> None:
        """At the window's end: paused until a seek (or stop); then play from there."""
        if self._seek_to is None:
            self._anchor(self._end_ns)
            self._paused = True
        while self._seek_to is None and not self._quit:
            self._changed.clear()
            await self._changed.wait()
        if self._seek_to is not None:
            target, self._seek_to = self._seek_to, None
            if target <= self._last_sent:
                self._restart(target)
            else:
                self._forward(target)

    def stop(self) -> None:
        """End the replay at the next record (the keyboard's q)."""
        self._quit = True
        self._changed.set()

    @property
    def _start_ns(self) -> int:
        return round(self.options.start * 1e9)

    @property
    def _end_ns(self) -> int:
        end = self.source.duration_ns
        return end if self.options.end is None else min(end, round(self.options.end * 1e9))

    @property
    def event_source(self) -> str:
        """``HOST:PORT`` the replay sends from (its Welcome names it), "" before it runs."""
        if self._sock is None or self._sock.fileno() < 0:
            return ""
        return "{}:{}".format(*self._sock.getsockname()[:2])

    def _open_socket(self) -> socket.socket:
        opts = self.options
        if opts.destination is not None:
            check_interface(opts.destination[0])
            return open_unicast_socket(0, opts.interface)
        return open_send_socket(MulticastConfig(interface=opts.interface))

    def _anchor(self, position_ns: int) -> None:
        self._anchor_pos = position_ns
        self._anchor_clock = time.perf_counter()

    def _position_ns(self) -> int:
        if self._paused:
            return self._anchor_pos
        if self._speed == math.inf:
            return self._anchor_pos
        return self._anchor_pos + round((time.perf_counter() - self._anchor_clock) * 1e9
                                        * self._speed)

    def _restart(self, target_ns: int) -> None:
        """Continue from ``target_ns``: state rebuilt, clients told to rejoin."""
        if self.server is not None:
            self.server.announce_restart()
        self.state = self.state_at(target_ns - 1)
        self.events.clear()
        self._anchor(target_ns)

    def _load(self, i: int) -> RecordChunk | None:
        chunk = self.source.readable(i, self._warn)
        self.stats.damaged_chunks = len(self.source.damaged)
        return chunk

    def _warn(self, message: str) -> None:
        self.stats.warnings.append(message)
        self.out(f"warning: {message}")

    async def _play(self) -> None:
        """From the anchor to the window's end; a seek continues from its target."""
        floor = self._anchor_pos
        self._last_sent = floor - 1
        chunks = self.source.chunks
        i = self.source.chunk_at(floor)
        ahead: dict[tuple[int, int], _Batch | None] = {}

        def prepare(j: int, floor: int) -> _Batch | None:
            if (j, floor) not in ahead:
                chunk = self._load(j) if j < len(chunks) else None
                ahead[(j, floor)] = None if chunk is None else self._prepare(chunk, floor)
            return ahead[(j, floor)]

        while i < len(chunks) and not self._quit:
            if int(chunks["first_ns"][i]) > self._end_ns:
                break
            batch = prepare(i, floor)
            ahead.clear()
            i += 1
            if batch is None:
                continue
            # the next chunk is prepared while this one waits, off the send's critical path
            self._idle = functools.partial(prepare, i, floor)
            target = await self._send(batch)
            if target is not None:
                if target <= self._last_sent:
                    self._restart(target)
                else:
                    self._forward(target)
                floor = target
                self._last_sent = target - 1
                i = self.source.chunk_at(target)

    def _forward(self, target_ns: int) -> None:
        """A seek ahead: follow the skipped records' state without sending them."""
        lo = self.source.chunk_at(self._last_sent)
        hi = self.source.chunk_at(target_ns)
        for i in range(lo, min(hi + 1, len(self.source.chunks))):
            chunk = self._load(i)
            if chunk is None:
                continue
            t = chunk.time_ns.astype(np.int64)
            keep = (t > self._last_sent) & (t < target_ns) & (chunk.flags & FLAG_UNICAST == 0)
            if keep.any():
                self.state.update(chunk.take(keep))
        self._anchor(target_ns)
        if self.server is not None:  # the world jumped: clients fetch it as it is now
            self.server.announce_restart()

    def _prepare(self, chunk: RecordChunk, floor_ns: int) -> _Batch | None:
        t = chunk.time_ns.astype(np.int64)
        unicast = (chunk.flags & FLAG_UNICAST) != 0
        keep = (~unicast) & (t >= floor_ns) & (t <= self._end_ns)
        self.stats.unicast_skipped += int(unicast.sum())
        if not keep.any():
            return None
        if keep.all():  # the common case: only the payload is copied (it gets rewritten)
            chunk = replace(chunk, payload=chunk.payload.copy())
        else:
            chunk = chunk.take(keep)
            t = chunk.time_ns.astype(np.int64)
        if (np.diff(t) < 0).any():
            order = np.argsort(t, kind="stable")
            chunk, t = chunk.take(order), t[order]
        chunk, pdus = without_group_trailers(chunk, index_pdus(chunk))
        pdus = lenient_index(chunk, self.stats.leniency, pdus)
        t = chunk.time_ns.astype(np.int64)
        if self.options.exercise is not None:
            chunk.payload[pdus.start + 1] = self.options.exercise
        keys, state_starts, state_record = entity_state_starts(chunk, pdus)
        starts = chunk.starts
        ends = starts + chunk.length.astype(np.int64)
        pdu_count = np.bincount(pdus.record, minlength=len(chunk))
        pdu_count[~pdus.valid] = 1
        return _Batch(chunk, t, starts.tolist(), ends.tolist(), self._addresses(chunk),
                      pdus.record, pdus.start, pdu_count, keys, state_starts, state_record,
                      event_records(chunk, pdus))

    def _addresses(self, chunk: RecordChunk) -> list[tuple[str, int]]:
        """Each record's destination: its group (a unicast one goes to the session group),
        resolved once per distinct (group, port) of the chunk."""
        if self.options.destination is not None:
            return [self.options.destination] * len(chunk)
        pairs = (chunk.dst_addr.astype(np.int64) << 16) | chunk.dst_port
        unique, which = np.unique(pairs, return_inverse=True)
        targets = self._targets
        session = (self.header.session_group, self.header.session_port)
        resolved = []
        for pair in unique.tolist():
            target = targets.get(pair)
            if target is None:
                address, port = pair >> 16, pair & 0xFFFF
                target = targets[pair] = (ipv4_str(address), port) if address >> 28 == 0xE \
                    else session
            resolved.append(target)
        return [resolved[i] for i in which.tolist()]

    async def _send(self, batch: _Batch) -> int | None:
        """Send a prepared chunk on time; returns a seek target if one interrupted it."""
        sock = self._sock
        assert sock is not None
        times = batch.times
        n = len(times)
        view = memoryview(batch.chunk.payload)
        k = 0
        stamp_pos = batch.pdu_start + 4
        absolute = batch.chunk.payload[batch.pdu_start + 7] & 1 if len(stamp_pos) else None
        while k < n:
            if self._quit:
                return None
            due = int(times[k])
            if self._speed != math.inf or self._paused:
                ready = await self._wait_until(due)
                if not ready:
                    target, self._seek_to = self._seek_to, None
                    return target
            now_pos = self._position_ns() if self._speed != math.inf else self._end_ns
            m = int(np.searchsorted(times, max(now_pos, due), side="right"))
            if self._seek_to is not None:
                target, self._seek_to = self._seek_to, None
                return target
            if self.options.rewrite_timestamps and absolute is not None:
                self._stamp(batch, stamp_pos, absolute, k, m)
            i = k
            while i < m:  # a full send buffer only pauses the loop; then it goes on at i
                i = _send_range(sock, view, batch, i, m)
                if i < m:
                    await asyncio.sleep(0.0002)
            self._follow(batch, k, m)
            self.stats.records += m - k
            self.stats.pdus += int(batch.pdu_count[k:m].sum())
            self.stats.bytes += batch.ends[m - 1] - batch.starts[k]
            self._last_sent = int(times[m - 1])
            if self._speed == math.inf:
                self._anchor(self._last_sent)
                await asyncio.sleep(0)
            k = m
        return None

    def _stamp(self, batch: _Batch, stamp_pos: np.ndarray, absolute: np.ndarray, k: int,
               m: int) -> None:
        """DIS timestamps of records [k, m) set to now (absolute: UTC past the hour)."""
        lo, hi = np.searchsorted(batch.pdu_record, [k, m])
        if hi <= lo:
            return
        value = dis_timestamps(time.time() % 3600.0, absolute[lo:hi]).astype(">u4")
        where = stamp_pos[lo:hi, None] + np.arange(4)
        batch.chunk.payload[where] = value.view(np.uint8).reshape(-1, 4)

    def _follow(self, batch: _Batch, k: int, m: int) -> None:
        """The late-join state after records [k, m)."""
        lo, hi = np.searchsorted(batch.state_record, [k, m])
        if hi > lo:
            self.state.add_states(*latest_rows(batch.chunk.payload, batch.state_keys[lo:hi],
                                               batch.state_starts[lo:hi]))
        for record in batch.events[(batch.events >= k) & (batch.events < m)].tolist():
            datagram = batch.chunk.datagram(record)
            tag = self.state.apply_event(datagram)
            if tag is not None:
                self.events[tag] = datagram
                if len(self.events) > 4096:
                    self.events.pop(next(iter(self.events)))

    async def _wait_until(self, due_ns: int) -> bool:
        """Until the replay position reaches ``due_ns``; False when a seek came first."""
        while True:
            if self._seek_to is not None:
                return False
            if self._quit:
                return True
            if self._paused:
                self._changed.clear()
                await self._changed.wait()
                continue
            left = (due_ns - self._position_ns()) / 1e9 / self._speed
            if left <= 0:
                return True
            if left > IDLE_S and self._idle is not None:
                job, self._idle = self._idle, None
                job()
                continue
            if left > SPIN_S:
                # short sleeps keep pause/seek responsive without a waiter task per wait
                await asyncio.sleep(min(left - SPIN_S, 0.05))
                continue
            deadline = time.perf_counter() + left
            while time.perf_counter() < deadline:
                pass
            return True

    async def _progress(self) -> None:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        columns = (TextColumn("{task.description}"), BarColumn(),
                   TextColumn("{task.fields[where]}"), TextColumn("{task.fields[rate]}"),
                   TimeElapsedColumn())
        total = max(1e-9, (self._end_ns - self._start_ns) / 1e9)
        with Progress(*columns, transient=True) as bar:
            task = bar.add_task(f"replay {Path(self.source.name).name}", total=total)
            last_pdus, last_time = 0, time.perf_counter()
            while True:
                await asyncio.sleep(0.25)
                now = time.perf_counter()
                rate = (self.stats.pdus - last_pdus) / max(1e-9, now - last_time)
                last_pdus, last_time = self.stats.pdus, now
                position = min(self.position, self._end_ns / 1e9)
                state = "paused" if self._paused else f"{self._speed:g}x"
                bar.update(task, completed=position - self._start_ns / 1e9,
                           where=f"{position:7.1f}/{self.duration:.1f} s {state}",
                           rate=f"{rate:,.0f} PDUs/s")


# ------------------------------------------------------------------------------ serving


class ReplayServer:
    """The server's half of docs/SESSION_PROTOCOL.md for a replay, whose world is read-only.

    It reuses the server's pieces: the control port's queue socket, the session table and
    rate limits, AuthTrailer checks, and the late-join TCP service; what differs is where
    the world comes from (the replay's state) and that intents are ignored.
    """

    def __init__(self, replayer: Replayer, control: ControlPort, world_url: str) -> None:
        self.replayer = replayer
        self.control = control
        self.world_url = world_url
        self.sessions = SessionTable()
        self.receiver = ControlReceiver(self.sessions)  # no secret, no anonymous budget
        self.rejected = Rejects()
        self.rejects = self.rejected.counts

    @classmethod
    @contextlib.asynccontextmanager
    async def serving(cls, replayer: Replayer):
        opts = replayer.options
        try:
            control = await ControlPort.open(opts.control_port, opts.interface, 1 << 20, 4096)
        except OSError as exc:
            raise ReplayError(f"cannot serve late joiners on {opts.interface}:"
                              f"{opts.control_port} ({exc}); use --no-serve or "
                              f"--control-port") from exc
        server: ReplayServer | None = None
        try:
            service = LateJoinService(lambda token: server.late_join(token) if server else None,
                                      lambda reason: server.reject(reason) if server else None)
            try:
                tcp = await asyncio.start_server(service.handle, opts.interface,
                                                 opts.snapshot_port)
            except OSError as exc:
                raise ReplayError(f"cannot serve snapshots on {opts.interface}:"
                                  f"{opts.snapshot_port} ({exc.strerror})") from exc
            port = tcp.sockets[0].getsockname()[1]
            server = cls(replayer, control, f"tcp://{opts.interface}:{port}")
            pump = asyncio.get_running_loop().create_task(server.pump())
            try:
                yield server
            finally:
                pump.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await pump
                tcp.close()
        finally:
            await control.aclose()

    def reject(self, reason: str) -> None:
        self.rejects[reason] = self.rejects.get(reason, 0) + 1

    @property
    def simulation_time(self) -> float:
        start = self.replayer.header.start_state
        return (start.simulation_time if start else 0.0) + self.replayer.position

    async def pump(self) -> None:
        items = self.control.items
        while True:
            await asyncio.sleep(0.01)
            now = time.monotonic()
            while items:
                data, address = items.popleft()
                self.handle(data, address, now)
            for session in self.sessions.expired(now, SESSION_TIMEOUT_S):
                self.sessions.drop(session)

    def handle(self, data: bytes, address: tuple[str, int], now: float) -> None:
        """One control datagram: Join, Heartbeat, Leave, Nack, StatusRequest; the rest is
        counted and ignored (nothing changes a recorded world). Whatever one datagram
        raises is one counted reject: the pump serves everyone and must not end."""
        try:
            self._handle(data, address, now)
        except Exception as exc:
            self.rejected.unexpected(exc, where="control", source=f"{address[0]}:{address[1]}")

    def _handle(self, data: bytes, address: tuple[str, int], now: float) -> None:
        verdict = self.receiver.receive(data, address, now)
        if isinstance(verdict, Rejected):
            self.reject(verdict.reason if verdict.error is None
                        else f"malformed_{verdict.error.reason}")
        elif isinstance(verdict, Anonymous):
            self._anonymous(verdict.pdu, address, now)
        else:
            for pdu in verdict.pdus:
                self._dispatch(verdict.session, pdu, address)

    def _anonymous(self, pdu: object, address: tuple[str, int], now: float) -> None:
        if isinstance(pdu, JoinPdu):
            existing = self.sessions.by_nonce(address, pdu.nonce)
            session = existing or self.sessions.create(
                pdu.nonce, pdu.client_name, address, pdu.multicast, now,
                RateLimit(SESSION_PDUS_PER_S, SESSION_BYTES_PER_S, now))
            if session.welcome is None:
                self.replayer.stats.late_joins += 1
                header = self.replayer.header
                session.welcome = WelcomePdu(
                    nonce=pdu.nonce, session_token=session.token, site=session.site,
                    application=session.application, avatar=None,
                    group_plan=header.group_plan, world_hash=header.world_hash,
                    world_url=self.world_url, simulation_time=self.simulation_time,
                    heartbeat_interval=1.0, timeout=SESSION_TIMEOUT_S,
                    event_source=self.replayer.event_source)
            self._reply(address, session.welcome)
        elif isinstance(pdu, StatusRequestPdu):
            self._reply(address, self._status(pdu.nonce))
        else:
            self.reject("needs_session")

    def _dispatch(self, session: Session, pdu: object, address: tuple[str, int]) -> None:
        if isinstance(pdu, HeartbeatPdu):
            self._reply(address, HeartbeatPdu(session_token=session.token,
                                              sequence=pdu.sequence, sent_time=pdu.sent_time))
        elif isinstance(pdu, LeavePdu):
            self.sessions.drop(session)
        elif isinstance(pdu, NackPdu):
            self._nack(pdu, address)
        elif isinstance(pdu, StatusRequestPdu):
            self._reply(address, self._status(pdu.nonce))
        elif not isinstance(pdu, InterestPdu):
            self.reject("read_only_replay")

    def _nack(self, nack: NackPdu, address: tuple[str, int]) -> None:
        window = replay_window(self.replayer.events, nack.channel,
                               self.replayer.state.channels.get(nack.channel, 0))
        answer = answer_nack(window, nack.channel, nack.ranges)
        if answer.datagrams:
            self.control.send(answer.datagrams, address)
        if answer.gone is not None:
            self._reply(address, answer.gone)

    def _status(self, nonce: int) -> StatusReportPdu:
        stats = self.replayer.stats
        return StatusReportPdu(nonce=nonce, stats={
            "replay_position": self.replayer.position, "replay_duration": self.replayer.duration,
            "replay_speed": min(self.replayer.speed, 1e9), "clients": float(len(self.sessions)),
            "entities": float(len(self.replayer.state.entity_rows()[0])),
            "simulation_time": self.simulation_time, "pdus_out": float(stats.pdus),
            "rejects": float(sum(self.rejects.values()))})

    def _reply(self, address: tuple[str, int], pdu: object) -> None:
        self.control.send([pdu.encode()], address)  # type: ignore[attr-defined]

    def late_join(self, request: bytes) -> list[bytes] | None:
        """The snapshot frames at the replay's position, for a joined session's request.

        The replay holds no secret, so a client that signs its request (it was given one)
        is served by the token that starts it, like any other."""
        if self.sessions.get(bytes(request[:TOKEN_SIZE])) is None:
            return None
        state = self.replayer.state
        rows = snapshot_rows(self.replayer)
        header = LateJoinHeader(self.simulation_time, self.replayer.header.world_hash,
                                dict(state.channels), len(rows), owner_rows(state.owners))
        return late_join_frames(header, rows.tobytes())

    def announce_restart(self) -> None:
        """After a jump back: Stop/Freeze on the session group, so clients rejoin and fetch
        the world as it is at the new position."""
        stop = StopFreezePdu(header=PduHeader(timestamp=dis_timestamp(time.time() % 3600.0)),
                             originating_id=EntityId(1, 1, 0),
                             receiving_id=EntityId(0xFFFF, 0xFFFF, 0xFFFF),
                             reason=STOP_REASON_RESTART, frozen_behavior=0, request_id=0)
        header = self.replayer.header
        target = self.replayer.options.destination or (header.session_group,
                                                       header.session_port)
        with contextlib.suppress(OSError):
            assert self.replayer._sock is not None
            self.replayer._sock.sendto(stop.encode(), target)
        for session in list(self.sessions):
            self.sessions.drop(session)


def without_group_trailers(chunk: RecordChunk, pdus: PduIndex) -> tuple[RecordChunk, PduIndex]:
    """The chunk with the multicast group trailers cut off (records that held nothing else
    dropped). A recording keeps the live server's trailers, which no longer verify once
    replayed (the DIS timestamps are rewritten, the counters are old), and a replay's
    Welcome hands out no group key, so its clients check none."""
    if not len(pdus.record):
        return chunk, pdus
    payload = chunk.payload
    last = np.r_[pdus.record[1:] != pdus.record[:-1], True]
    trailer = (last & (pdus.length == TRAILER_SIZE)
               & (pdus.types(payload) == AuthTrailerPdu.PDU_TYPE)
               & (pdus.families(payload) == EXTENSION_FAMILY))
    if not trailer.any():
        return chunk, pdus
    length = chunk.length.astype(np.int64)
    length[pdus.record[trailer]] -= TRAILER_SIZE
    cut = replace(chunk, length=length.astype(chunk.length.dtype),
                  payload=gather(payload, chunk.starts, length))
    if not length.all():
        cut = cut.take(length > 0)
    return cut, index_pdus(cut)


def _send_range(sock: socket.socket, view: memoryview, batch: _Batch, k: int, m: int) -> int:
    """Send records [k, m) as fast as the socket takes them; the index where a full send
    buffer stopped it (m when all went)."""
    sendto = sock.sendto
    i = k
    try:
        for a, b, target in zip(batch.starts[k:m], batch.ends[k:m], batch.addresses[k:m],
                                strict=True):
            sendto(view[a:b], target)
            i += 1
    except (BlockingIOError, InterruptedError):
        return i
    except OSError as exc:
        target = batch.addresses[i]
        raise ReplayError(f"cannot send to {target[0]}:{target[1]}: {exc.strerror or exc}"
                          ) from exc
    return m


@contextlib.contextmanager
def _keyboard(replayer: Replayer):
    """Space pauses/resumes, arrows seek ±10 s, +/- change speed, q quits."""
    import termios
    import tty

    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    loop = asyncio.get_running_loop()

    def press() -> None:
        data = os.read(fd, 16)
        if b" " in data:
            replayer.toggle()
        if b"\x1b[C" in data:
            replayer.seek(replayer.position + 10.0)
        elif b"\x1b[D" in data:
            replayer.seek(replayer.position - 10.0)
        if b"+" in data and replayer.speed != math.inf:
            replayer.set_speed(min(1000.0, replayer.speed * 2))
        elif b"-" in data and replayer.speed != math.inf:
            replayer.set_speed(max(0.1, replayer.speed / 2))
        if b"q" in data or b"\x03" in data:
            replayer.stop()

    tty.setcbreak(fd)
    loop.add_reader(fd, press)
    try:
        yield
    finally:
        loop.remove_reader(fd)
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


def replay_window(events: dict[tuple[int, int], bytes], channel: int, last: int
                  ) -> MappedWindow:
    """A replay's kept event datagrams of one channel as the window :func:`answer_nack`
    reads: the recording may have holes (what its recorder missed); ``last`` is the
    channel's position in the replay."""
    kept = {seq: datagram for (kept_channel, seq), datagram in events.items()
            if kept_channel == channel}
    return MappedWindow(kept, min(kept) if kept else last + 1, max([last, *kept]))


def snapshot_rows(replayer: Replayer) -> np.ndarray:
    """The late-join Entity State rows at the replay's position, rewritten like the stream."""
    _, rows = replayer.state.entity_rows()
    rows = rows.copy()
    if replayer.options.exercise is not None:
        rows[:, 1] = replayer.options.exercise
    if len(rows) and replayer.options.rewrite_timestamps:
        stamps = dis_timestamps(time.time() % 3600.0, rows[:, 7] & 1).astype(">u4")
        rows[:, 4:8] = stamps.view(np.uint8).reshape(-1, 4)
    assert rows.shape[1] == ESPDU_SIZE
    return rows


def realtime_priority() -> None:
    """SCHED_FIFO for this process: sub-millisecond timing on a busy machine (needs root
    or CAP_SYS_NICE; the waits sleep, only the last 1.5 ms before a send spins)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    except (OSError, AttributeError) as exc:
        raise ReplayError(f"cannot get real-time priority: {exc}") from exc


def run_replay(source: str, options: ReplayOptions, out: Callable[[str], None] = print,
               realtime: bool = False) -> ReplayStats:
    """``dve replay``'s main."""
    if realtime:
        realtime_priority()

    async def main() -> ReplayStats:
        replayer = Replayer(source, options, out)
        for warning in replayer.stats.warnings:
            out(f"warning: {warning}")
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(signum, replayer.stop)
        return await replayer.run()

    with asyncio.Runner(loop_factory=new_event_loop) as runner:
        return runner.run(main())

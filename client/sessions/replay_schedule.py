"""A replay's timing: records re-emitted on their original schedule, scaled by ``speed``.

Datagrams are re-emitted, bytes as recorded, to their multicast groups (or one unicast
destination) with their original timing scaled by ``speed``; exercise ids and DIS
timestamps are rewritten in place, a whole batch at a time (numpy over the byte offsets
the length fields give). PDU types the codec does not know pass through: their bodies are
sent byte for byte, and only the common DIS header is rewritten like every other PDU's
(so ``--exercise`` moves the whole stream, foreign PDUs included). Pause, seek (either
way), speed changes and looping move the schedule's anchor; a seek or a loop has the
stand-in server (:mod:`.standin_server`) tell clients to rejoin.

Public API (the viewer drives it): ``Replayer(source, options)``, ``await run()``,
``pause()``, ``resume()``, ``seek(seconds)``, ``set_speed(factor)``, ``position``,
``duration``, ``paused``, ``speed``, ``stats`` and ``entity_states_at(seconds)``.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import math
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from dve.client.sessions.replay_cli import ReplayOptions
from dve.client.sessions.replay_keys import replay_keys
from dve.client.sessions.replay_sources import ReplayError, open_source, without_group_trailers
from dve.client.sessions.standin_server import ReplayServer
from dve.protocol.batch import EntityStateBatch
from dve.protocol.header import dis_timestamps
from dve.protocol.lenient import Leniency
from dve.protocol.lenient_index import lenient_index
from dve.protocol.session_file import (
    FLAG_UNICAST,
    RecordChunk,
    SessionState,
    entity_state_starts,
    event_records,
    index_pdus,
    ipv4_str,
    latest_rows,
)
from dve.protocol.transport import (
    MulticastConfig,
    check_interface,
    open_send_socket,
    open_unicast_socket,
)

#: Wake this long before a send is due and spin the rest (the loop's timer is ms-coarse).
SPIN_S = 0.0015
#: A wait at least this long may first prepare the next chunk.
IDLE_S = 0.02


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
        states up to then, tracked heads included), for a late joiner or a viewer's
        scrubbing."""
        return self.state_at(round(seconds * 1e9)).entity_states()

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
                stack.enter_context(replay_keys(self))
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

"""A real `dve server` process in a network namespace and a minimal raw-socket test client.

Not a client library (that is dve.client): just enough of SESSION_PROTOCOL.md to drive the
server from tests — Join/Welcome, signed datagrams, heartbeats, the event stream with its
sequence numbers, Entity State per entity, Nack and the late-join snapshot. The session's
rules are the protocol's client machine (:class:`~dve.protocol.session.client.ClientSession`:
nonce, challenge answer, Welcome, trailer counter) and the sequenced events go through the
client's recovery machine (:class:`~dve.protocol.session.recovery.EventRecovery`: in-order
release, duplicates, gaps). A test "loses" events with :meth:`TestClient.drop` (their
multicast copies are discarded on receipt, so the machine sees a real gap) and asks for
them back with :meth:`TestClient.recover`. Every wait is bounded.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import AsyncIterator, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dve.client.membership import room_pool_of
from dve.interest_mgmt.groups import GroupPool
from dve.protocol.batch import ESPDU_SIZE, decode_entity_states
from dve.protocol.bundle import unbundle
from dve.protocol.codec import AnyPdu, decode
from dve.protocol.errors import ProtocolError
from dve.protocol.extension import (
    DEFAULT_ROOM_POOL,
    EventSequencePdu,
    GonePdu,
    HeartbeatPdu,
    JoinChallengePdu,
    NackPdu,
    WelcomePdu,
)
from dve.protocol.frames import FRAME_LENGTH, frame
from dve.protocol.group_auth import strip_trailer
from dve.protocol.pdus import EntityStatePdu
from dve.protocol.session.auth import sign
from dve.protocol.session.client import ClientSession, SendJoin, Welcomed
from dve.protocol.session.late_join import LateJoinAssembler
from dve.protocol.session.recovery import EventRecovery
from dve.protocol.transport import MulticastConfig, MulticastReceiver, UdpEndpoint
from dve.sim.physics.worldfile import load_default_world

from netns import NetNamespace

CONTROL = ("127.0.0.1", 3001)
SNAPSHOT = ("127.0.0.1", 3002)
SESSION_GROUP = "239.255.0.1"
START_TIMEOUT_S = 20.0
_DEFAULT_WORLD = load_default_world()
#: Bodies of the embedded default world: the server's entities before any client joins.
DEFAULT_WORLD_ENTITIES = _DEFAULT_WORLD.world.count


def room_groups(pool: GroupPool, rooms: int = len(_DEFAULT_WORLD.rooms)) -> list[str]:
    """The groups the default world's rooms publish to in ``pool`` (room ``i`` uses group
    ``i`` mod its size)."""
    return [pool.endpoint(i % pool.size)[0] for i in range(rooms)]


#: Listened to before any Welcome (the protocol's default room pool), so nothing published
#: as a client joins is missed; each Welcome's plan then adds its own room pool's groups.
DEFAULT_ROOM_GROUPS = tuple(room_groups(GroupPool(DEFAULT_ROOM_POOL)))


@dataclass
class ServerProcess:
    """A running `dve server` inside a namespace; ``stderr`` is its log file."""

    process: subprocess.Popen[str]
    log_path: Path
    listening: str

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> tuple[int, float]:
        """Send ``sig``; return the exit code and how long the exit took."""
        started = time.monotonic()
        self.process.send_signal(sig)
        code = self.process.wait(timeout)
        return code, time.monotonic() - started


@contextlib.contextmanager
def run_server(ns: NetNamespace, *args: str, env: dict[str, str] | None = None
               ) -> Iterator[ServerProcess]:
    """Start `dve server ARGS` in ``ns`` and wait (bounded) until it prints where it listens."""
    log = Path(tempfile.mkstemp(prefix="dve-server-", suffix=".log")[1])
    argv = [sys.executable, "-m", "dve", "server", "--metrics-port", "0", *args]
    environment = {**os.environ, **(env or {})}
    with open(log, "w") as stderr:
        process = ns.popen(argv, stdout=subprocess.PIPE, stderr=stderr, text=True,
                           env=environment)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.append(process.stdout.readline()),
                              daemon=True)
    reader.start()
    reader.join(START_TIMEOUT_S)
    try:
        if not lines or "listening" not in lines[0]:
            raise AssertionError(f"server did not start: {log.read_text()}")
        yield ServerProcess(process, log, lines[0])
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(5)
        print(f"--- server log (exit {process.returncode}) ---\n{log.read_text()[-4000:]}")
        log.unlink(missing_ok=True)


def parse_event(data: bytes) -> tuple[EventSequencePdu, AnyPdu] | None:
    """(tag, event PDU) of a session-group datagram, None if it is not one: the event PDU
    first and its EventSequence after it, the only layout the server sends."""
    try:
        parts = unbundle(data)
        if len(parts) != 2:
            return None
        event, tag = decode(parts[0]), decode(parts[1])
    except ProtocolError:
        return None
    if not isinstance(tag, EventSequencePdu):
        return None
    return tag, event


class TestClient:
    """One client session over real sockets (control endpoint + one multicast receiver).

    ``events`` holds what the recovery machine released, by sequence and in order (an event
    after a gap waits in the machine until the gap is filled). The machine starts from the
    first event heard, or with ``snapshot`` from :meth:`start_events` (a snapshot's
    channel positions), as a real client's does. Nothing is Nacked unless a test asks
    (:meth:`nack`, :meth:`recover`), so a test controls every Nack the server sees.
    """

    __test__ = False  # not a pytest class

    def __init__(self, name: str, control: UdpEndpoint, receiver: MulticastReceiver | None,
                 secret: bytes | None, server: tuple[str, int] = CONTROL,
                 snapshot: bool = False) -> None:
        self.name = name
        self.server = server
        self.control = control
        self.receiver = receiver
        self.secret = secret
        self.session = ClientSession(name, wants_avatar=True, multicast=True, secret=secret)
        #: Join the rooms' groups of each Welcome's plan (``connect`` without ``groups``).
        self.rooms_from_welcome = False
        self.recovery = EventRecovery()
        self._started = False
        self._auto_start = not snapshot
        self._dropping: set[int] = set()  # sequences whose multicast copy is "lost"
        self.events: dict[int, AnyPdu] = {}  # released by the recovery machine, in order
        self.resent: dict[int, AnyPdu] = {}  # events that came back by unicast (recovery)
        self.states: dict[tuple[int, int, int], EntityStatePdu] = {}
        self.replies: asyncio.Queue[AnyPdu] = asyncio.Queue()
        self.multicast_datagrams = 0
        self._tasks: list[asyncio.Task[None]] = []

    @property
    def welcome(self) -> WelcomePdu | None:
        return self.session.welcome

    @welcome.setter
    def welcome(self, welcome: WelcomePdu | None) -> None:
        self.session.welcome = welcome

    @property
    def counter(self) -> int:
        """The last AuthTrailer counter sent (a test may set it to replay or skip)."""
        return self.session.counter

    @counter.setter
    def counter(self, counter: int) -> None:
        self.session.counter = counter

    @classmethod
    @contextlib.asynccontextmanager
    async def connect(cls, name: str, *, multicast: bool = True, secret: bytes | None = None,
                      groups: tuple[str, ...] | None = None,
                      server: tuple[str, int] = CONTROL, port: int = 3000,
                      snapshot: bool = False) -> AsyncIterator[TestClient]:
        """``groups`` None: the session group and the rooms' groups (those of the default
        room pool at once, those of each Welcome's plan once welcomed). ``snapshot``: hold
        the events until :meth:`start_events`."""
        control = await UdpEndpoint.open(0)
        receiver = (await MulticastReceiver.open(MulticastConfig(port=port),
                                                 groups or (SESSION_GROUP, *DEFAULT_ROOM_GROUPS))
                    if multicast else None)
        client = cls(name, control, receiver, secret, server, snapshot)
        client.rooms_from_welcome = groups is None
        client._tasks.append(asyncio.create_task(client._read_control()))
        if receiver is not None:
            client._tasks.append(asyncio.create_task(client._read_multicast()))
        try:
            yield client
        finally:
            for task in client._tasks:
                task.cancel()
            await control.aclose()
            if receiver is not None:
                await receiver.aclose()

    # ------------------------------------------------------------------ events
    def drop(self, sequences: Iterable[int]) -> None:
        """Lose these events on the group: the next multicast copy of each is discarded on
        receipt, so the machine sees a real gap (a resend by unicast still gets through)."""
        self._dropping.update(sequences)

    def start_events(self, channels: dict[int, int]) -> None:
        """A snapshot covers each channel up to ``channels[c]``: release what follows."""
        self.events.update(event for _, event in self.recovery.start(channels))
        self._started = True

    @property
    def last_event(self) -> int:
        """The highest sequence released (0 before any)."""
        return max(self.events, default=0)

    def missing(self, up_to: int, channel: int = 0) -> list[tuple[int, int]]:
        """Inclusive ranges not released up to ``up_to``: the machine's gaps and what lies
        above everything it holds (a loss at the tail shows no gap; the test knows ``up_to``)."""
        state = self.recovery.channels.get(channel)
        if state is None or state.released is None:
            return [(1, up_to)] if up_to >= 1 else []
        top = max(state.held, default=state.released)
        tail = [(top + 1, up_to)] if top < up_to else []
        return [(a, min(b, up_to)) for a, b in state.missing() if a <= up_to] + tail

    def of_type(self, cls: type) -> list[AnyPdu]:
        """The released events of type ``cls``, in sequence order."""
        return [p for p in self.events.values() if isinstance(p, cls)]

    # ------------------------------------------------------------------ receiving
    def _take(self, data: bytes, unicast: bool) -> None:
        event = parse_event(data)
        if event is not None:
            tag, pdu = event
            if unicast:
                self.resent[tag.sequence] = pdu
            elif tag.sequence in self._dropping:
                self._dropping.discard(tag.sequence)
                return
            self.events.update(self.recovery.receive(tag.channel, tag.sequence,
                                                     (tag.sequence, pdu), time.monotonic()))
            if not self._started and self._auto_start:
                self.start_events({})  # from the first event heard
            return
        try:
            parts = unbundle(data)
        except ProtocolError:
            return
        if parts and all(len(p) == 144 and p[2] == 1 for p in parts):
            batch = decode_entity_states(data)
            for i, pdu in enumerate(decode(p) for p in parts):
                self.states[tuple(int(x) for x in batch.entity_id[i])] = pdu
            return
        for part in parts:
            with contextlib.suppress(ProtocolError):
                self.replies.put_nowait(decode(part))

    async def _read_control(self) -> None:
        while True:
            data, _ = await self.control.recv()
            self._take(data, unicast=True)

    async def _read_multicast(self) -> None:
        assert self.receiver is not None
        while True:
            data, _ = await self.receiver.recv()
            self.multicast_datagrams += 1
            self._take(strip_trailer(data), unicast=False)  # a group trailer, unchecked

    async def reply(self, cls: type | tuple[type, ...], timeout: float = 3.0) -> Any:
        """The next control reply of type ``cls`` (others are dropped)."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            pdu = await asyncio.wait_for(self.replies.get(), left)
            if isinstance(pdu, cls):
                return pdu
        raise TimeoutError(f"no {cls.__name__} within {timeout} s")

    # ------------------------------------------------------------------ sending
    async def send_raw(self, data: bytes) -> None:
        await self.control.send([data], self.server)

    async def send(self, *pdus: AnyPdu, counter: int | None = None,
                   token: bytes | None = None) -> None:
        """Send PDUs in one datagram with an AuthTrailer (the session's next counter)."""
        encoded = [p.encode() for p in pdus]
        if counter is None and token is None:
            await self.send_raw(self.session.seal(encoded, time.time()))
            return
        assert self.welcome is not None
        if counter is None:
            self.counter += 1
            counter = self.counter
        await self.send_raw(sign(b"".join(encoded), token or self.welcome.session_token,
                                 counter, self.secret))

    async def join(self, wants_avatar: bool = True, multicast: bool = True,
                   timeout: float = 5.0, nonce: int | None = None,
                   previous_token: bytes = b"", confirm: bool = True) -> WelcomePdu:
        """Join, answering the server's JoinChallenge with its cookie (same nonce). With
        ``confirm`` a first Heartbeat follows the Welcome at once, as a real client's does,
        so the session is no longer pending (a pending one ends after 3 s)."""
        session = self.session
        session.wants_avatar, session.multicast = wants_avatar, multicast
        session.previous_token = previous_token
        datagram = session.join(time.time(), nonce)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            await self.send_raw(datagram)
            try:
                reply = await self.reply((WelcomePdu, JoinChallengePdu), 1.0)
            except TimeoutError:
                continue
            event = session.receive(reply, time.monotonic())
            if isinstance(event, SendJoin):
                datagram = event.datagram
            elif isinstance(event, Welcomed):
                return await self._welcomed(event.welcome, confirm)
        raise TimeoutError("no Welcome")

    async def _welcomed(self, welcome: WelcomePdu, confirm: bool) -> WelcomePdu:
        if self.receiver is not None and self.rooms_from_welcome:
            for group in room_groups(room_pool_of(welcome.group_plan)):
                self.receiver.join(group)
        if confirm:
            await self.send(HeartbeatPdu(session_token=welcome.session_token, sequence=0,
                                         sent_time=time.monotonic()))
        return welcome

    async def heartbeat(self, sequence: int = 1) -> HeartbeatPdu:
        assert self.welcome is not None
        await self.send(HeartbeatPdu(session_token=self.welcome.session_token,
                                     sequence=sequence, sent_time=time.monotonic()))
        deadline = time.monotonic() + 3.0
        while True:
            echo = await self.reply(HeartbeatPdu, max(0.01, deadline - time.monotonic()))
            if echo.sequence == sequence:
                return echo

    async def nack(self, ranges: tuple[tuple[int, int], ...]) -> None:
        await self.send(NackPdu(channel=0, ranges=ranges))

    async def recover(self, up_to: int, timeout: float = 10.0) -> None:
        """Nack what is missing up to ``up_to`` every 0.2 s until nothing is (bounded: the
        caller asserts on :meth:`missing`); a Gone raises. The test's own impatient
        schedule, not the machine's back-off: a lossy path may need many rounds."""
        deadline = time.monotonic() + timeout
        while (missing := self.missing(up_to)) and time.monotonic() < deadline:
            await self.nack(tuple(missing[:200]))
            await asyncio.sleep(0.2)
            while not self.replies.empty():
                reply = self.replies.get_nowait()
                if isinstance(reply, GonePdu):
                    raise AssertionError(f"events gone before {reply.first_available}")

    async def wait_for(self, predicate: Any, timeout: float = 5.0, what: str = "") -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what or predicate}")
            await asyncio.sleep(0.05)

    async def heartbeat_for(self, seconds: float) -> None:
        """Keep the session alive while the test waits."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            await self.send(HeartbeatPdu(session_token=self.welcome.session_token, sequence=0,
                                         sent_time=0.0))
            await asyncio.sleep(0.5)


async def late_join_snapshot(request: bytes, timeout: float = 5.0
                             ) -> tuple[dict, list[EntityStatePdu]]:
    """Fetch the TCP snapshot: the header (as the wire's map) and every entity's Entity
    State. ``request`` is the session token (with a secret: ``dve.protocol.late_join_request``'s
    frame). The frames are read by the protocol's one :class:`LateJoinAssembler`."""
    reader, writer = await asyncio.wait_for(asyncio.open_connection(*SNAPSHOT), timeout)
    assembler = LateJoinAssembler()
    try:
        writer.write(frame(request))
        await writer.drain()
        while not assembler.done:
            (length,) = FRAME_LENGTH.unpack(
                await asyncio.wait_for(reader.readexactly(FRAME_LENGTH.size), timeout))
            assembler.add(await asyncio.wait_for(reader.readexactly(length), timeout))
    finally:
        writer.close()
    header, block = assembler.result()
    states = [decode(block[i:i + ESPDU_SIZE]) for i in range(0, len(block), ESPDU_SIZE)]
    return header.as_map(), states

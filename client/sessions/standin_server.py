"""A replay's stand-in server: it answers clients as a live server would, from the replay.

:class:`ReplayServer` answers Join, Heartbeat, Leave, Nack and StatusRequest on the control
port and serves the late-join snapshot from the recorded start state plus every Entity
State and event replayed so far, so ``dve client`` observers (and the viewer) treat it like
a live server. It drives the same sans-I/O session machines as the server
(:mod:`dve.protocol.session`) over the same shared transport (the control port's fair
queue and the late-join stream of :mod:`dve.protocol.transport`); after a seek or a loop
it multicasts Stop/Freeze, which makes clients rejoin and fetch the world as it is at the
new position.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import TYPE_CHECKING

import numpy as np

from dve.client.rejects import Rejects
from dve.client.sessions.replay_sources import ReplayError
from dve.protocol.enums import StopFreezeReason
from dve.protocol.extension import (
    HeartbeatPdu,
    InterestPdu,
    JoinPdu,
    LeavePdu,
    NackPdu,
    StatusReportPdu,
    StatusRequestPdu,
    WelcomePdu,
)
from dve.protocol.header import PduHeader, dis_timestamp, dis_timestamps
from dve.protocol.late_join_request import TOKEN_SIZE
from dve.protocol.pdus import StopFreezePdu
from dve.protocol.records import EntityId
from dve.protocol.session.auth import RateLimit
from dve.protocol.session.keys import owner_rows
from dve.protocol.session.late_join import LateJoinHeader, late_join_frames
from dve.protocol.session.nack import MappedWindow, answer_nack
from dve.protocol.session.receive import Anonymous, ControlReceiver, Rejected
from dve.protocol.session.sessions import Session, SessionTable
from dve.protocol.transport import ControlPort, LateJoinService

if TYPE_CHECKING:
    from dve.client.sessions.replay_schedule import Replayer

#: A replay's sessions: the server's defaults (docs/SESSION_PROTOCOL.md, "Limits").
SESSION_TIMEOUT_S = 12.0
SESSION_PDUS_PER_S = 600.0
SESSION_BYTES_PER_S = 512_000.0
#: Stop/Freeze reason for "the replay jumped": a recess (clients rejoin either way).
STOP_REASON_RESTART = StopFreezeReason.RECESS


class ReplayServer:
    """The server's half of docs/SESSION_PROTOCOL.md for a replay, whose world is read-only.

    It shares the server's pieces: the control port's fair queue and the late-join stream
    (:mod:`dve.protocol.transport`), the session table, rate limits and AuthTrailer checks
    (:mod:`dve.protocol.session`); what differs is where the world comes from (the
    replay's state) and that intents are ignored.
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
        states, count = snapshot_states(self.replayer)
        header = LateJoinHeader(self.simulation_time, self.replayer.header.world_hash,
                                dict(state.channels), count, owner_rows(state.owners))
        return late_join_frames(header, states)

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


def replay_window(events: dict[tuple[int, int], bytes], channel: int, last: int
                  ) -> MappedWindow:
    """A replay's kept event datagrams of one channel as the window :func:`answer_nack`
    reads: the recording may have holes (what its recorder missed); ``last`` is the
    channel's position in the replay."""
    kept = {seq: datagram for (kept_channel, seq), datagram in events.items()
            if kept_channel == channel}
    return MappedWindow(kept, min(kept) if kept else last + 1, max([last, *kept]))


def snapshot_states(replayer: Replayer) -> tuple[bytes, int]:
    """The late-join Entity States at the replay's position, tracked avatars' heads
    included, rewritten like the stream (exercise, timestamps): the PDUs back to back,
    and how many."""
    pdus, offsets = replayer.state.entity_pdus()
    out = np.frombuffer(pdus, np.uint8).copy()
    starts = offsets[:-1]
    if replayer.options.exercise is not None:
        out[starts + 1] = replayer.options.exercise
    if len(starts) and replayer.options.rewrite_timestamps:
        stamps = dis_timestamps(time.time() % 3600.0, out[starts + 7] & 1).astype(">u4")
        out[starts[:, None] + np.arange(4, 8)] = stamps.view(np.uint8).reshape(-1, 4)
    return out.tobytes(), len(starts)

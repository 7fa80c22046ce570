"""The thin client: one session, its sockets, and the tasks that keep it current.

Sequence (docs/SESSION_PROTOCOL.md): Join until Welcome (bounded; the time-out names the
address tried), join the session group and buffer events, fetch the snapshot, release the
buffered events after it, join the cell groups around the focus. While running: heartbeat,
Nack gaps, re-sync on Gone, expire silent entities, follow the focus with the memberships.
After the server's Stop/Freeze (or its silence past its time-out) the client forgets the
world and re-sends Join until a restarted server welcomes it.

Multicast ``auto`` (the default): when a group cannot be joined, or the joined groups stay
silent while traffic is due (:mod:`.multicast_probe`), the client leaves and joins again
asking the server to relay by unicast, logs why (``multicast_fallback``) and counts it.
"""

from __future__ import annotations

import asyncio
import contextlib
import random
import time
from collections.abc import Callable, Sequence
from types import TracebackType
from typing import Self

import numpy as np

from dve.client.chat import chat_pdu
from dve.client.config import ClientConfig
from dve.client.errors import ClientError, MulticastUnavailable
from dve.client.group_sockets import GroupSockets
from dve.client.joining import JoinAttempt
from dve.client.late_join import fetch_snapshot
from dve.client.logs import client_logger
from dve.client.membership import CellMembership
from dve.client.multicast_probe import MulticastProbe
from dve.client.receiver import DatagramReader
from dve.client.remote import Frame, RemoteEntities, entity_key
from dve.client.session import NotJoined, Session
from dve.client.stats import ClientStats
from dve.client.world import LocalWorld, match_world
from dve.protocol.codec import AnyPdu
from dve.protocol.enums import TransferRole
from dve.protocol.errors import GroupAuthError
from dve.protocol.extension import (
    AvatarControlPdu,
    GonePdu,
    GroupKeyPdu,
    HeartbeatPdu,
    InterestPdu,
    JoinChallengePdu,
    LeavePdu,
    MediumInterest,
    WelcomePdu,
)
from dve.protocol.logs import EventLog
from dve.protocol.pdus import StopFreezePdu, TransferOwnershipPdu
from dve.protocol.records import EntityId
from dve.protocol.session.recovery import EventRecovery
from dve.protocol.transport import Address, MulticastReceiver, TransportError, UdpEndpoint

Listener = Callable[[AnyPdu], None]


class _RelayNeeded(Exception):
    """Multicast proved unavailable in ``auto`` mode; the message says why."""


class Client:
    """A joined session and a live view of the world; use ``async with``."""

    def __init__(self, config: ClientConfig | None = None, *,
                 clock: Callable[[], float] = time.monotonic,
                 rng: random.Random | None = None) -> None:
        self.config = config or ClientConfig()
        self.clock = clock
        self.session = Session(self.config.name, self.config.wants_avatar,
                               self.config.multicast != "off", self.config.secret)
        self.probe = MulticastProbe(self.config.multicast_probe)
        #: Why the client switched to the unicast relay ("" while on multicast).
        self.relay_reason = ""
        self.log = EventLog(client_logger())
        self.remote = RemoteEntities(self.config.blend_time, self.config.entity_timeout)
        self.recovery = EventRecovery(rng)
        self.reader = DatagramReader()
        self.stats = ClientStats(drops=self.reader.drops)
        self.membership: CellMembership | None = None
        self.focus = np.zeros(3)
        self.listeners: list[Listener] = []
        self.failure: BaseException | None = None
        self._control: UdpEndpoint | None = None
        self._groups = GroupSockets(self.config.interface, self._listen,
                                    kernel_stamps=self.config.kernel_stamps)
        self._tasks: set[asyncio.Task[None]] = set()
        self._joining: JoinAttempt | None = None
        self._busy: asyncio.Task[None] | None = None  # a rejoin or a re-sync in progress
        self.last_stop_reason = ""
        self.world: LocalWorld | None = None
        self._world_hash = ""

    # ---------------------------------------------------------------- life cycle
    async def __aenter__(self) -> Self:
        await self.start()
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None,
                        exc: BaseException | None, tb: TracebackType | None) -> None:
        await self.close()

    async def start(self) -> WelcomePdu:
        """Join and late-join; raises :class:`ServerTimeout` when nobody answers."""
        try:
            self._control = await UdpEndpoint.open(0, self.config.interface)
            self._spawn(self._pump(self._control, unicast=True))
            self._spawn(self._maintain())  # heartbeats from the Welcome on, late join or not
            self._busy = asyncio.get_running_loop().create_task(
                self._join(self.config.join_timeout))
            await self._until_joined()
        except BaseException:
            await self.close()
            raise
        assert self.session.welcome is not None
        return self.session.welcome

    async def _until_joined(self) -> None:
        """Wait for the join in progress and for whatever replaced it: a Stop/Freeze during
        the late join cancels it for a rejoin (:meth:`_server_stopped`), which is waited
        for in turn. Awaiting the first task itself made its cancellation end ``start``,
        and with it every bot, observer and viewer a flood of Stop/Freeze caught joining."""
        while True:
            busy = self._busy
            assert busy is not None
            await asyncio.wait({busy})
            if self._busy is busy:
                busy.result()  # its failure (a time-out, ...) is the start's
                return

    async def close(self, reason: str = "client closed") -> None:
        """Leave (if joined), stop the tasks, close the sockets; safe to call twice."""
        if self.session.joined and self._control is not None and not self._control.closed:
            with contextlib.suppress(OSError, ClientError):
                await self._send_raw(self.session.leave_datagram(reason))
            self.session.forget()
        tasks = [t for t in (*self._tasks, self._busy) if t is not None]
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._tasks.clear()
        self._busy = None
        await self._groups.aclose()
        if self._control is not None:
            await self._control.aclose()
            self._control = None

    # ---------------------------------------------------------------- what it knows
    @property
    def welcome(self) -> WelcomePdu | None:
        return self.session.welcome

    @property
    def relayed(self) -> bool:
        """True while the server relays this client's traffic by unicast (no multicast)."""
        return not self.session.multicast

    @property
    def avatar_key(self) -> int | None:
        welcome = self.session.welcome
        return None if welcome is None or welcome.avatar is None else entity_key(welcome.avatar)

    def frame(self, now: float | None = None) -> Frame:
        """Smoothed poses of every remote entity at ``now`` (default: the clock's now)."""
        return self.remote.frame(self.clock() if now is None else now)

    def summary(self) -> dict[str, float]:
        now = self.clock()
        out = self.stats.summary(now, now - self.remote.table.last_update)
        out["rtt"] = self.session.rtt if self.session.rtt is not None else -1.0
        cells = self.membership is not None and self.session.multicast  # none in relay mode
        out["groups"] = float(len(self.membership.subscribed())) if cells else 0.0
        out["nacks"] = float(self.recovery.nacks_sent())
        out["duplicates"] = float(self.recovery.duplicates())
        out["relay"] = 0.0 if self.session.multicast else 1.0
        return out

    def set_focus(self, position: Sequence[float] | np.ndarray) -> None:
        """Where an observer looks; an avatar client follows its own avatar instead."""
        self.focus = np.asarray(position, np.float64).reshape(3)

    # ---------------------------------------------------------------- sending
    async def send(self, pdus: Sequence[AnyPdu]) -> None:
        """Send PDUs to the server in one datagram, sealed (and stamped with the wall clock)
        with this session's trailer."""
        await self._send_raw(self.session.seal([p.encode() for p in pdus]))

    async def control_avatar(self, velocity: Sequence[float], yaw_rate: float = 0.0) -> None:
        welcome = self._require_avatar()
        await self.send([AvatarControlPdu(entity_id=welcome.avatar,
                                          velocity=tuple(map(float, velocity)),
                                          yaw_rate=float(yaw_rate))])

    async def say(self, text: str) -> None:
        """A chat line from this client's avatar (the server announces it to everyone)."""
        welcome = self._require_avatar()
        await self.send([chat_pdu(welcome.avatar, text)])

    async def request_ownership(self, entity: EntityId) -> None:
        welcome = self._require_welcome()
        me = EntityId(welcome.site, welcome.application, 0)
        await self.send([TransferOwnershipPdu(originating_id=me, receiving_id=me,
                                              transfer_type=TransferRole.REQUEST,
                                              transfer_entity_id=entity)])

    def _require_welcome(self) -> WelcomePdu:
        if self.session.welcome is None:
            raise NotJoined("not joined to a server")
        return self.session.welcome

    def _require_avatar(self) -> WelcomePdu:
        welcome = self._require_welcome()
        if welcome.avatar is None:
            raise ClientError("this client has no avatar (join with wants_avatar)")
        return welcome

    async def _send_raw(self, datagram: bytes) -> None:
        if self._control is None:
            raise ClientError("client is closed")
        await self._control.send([datagram], self.config.control_address)
        self.stats.count_sent(self.clock(), len(datagram))

    # ---------------------------------------------------------------- joining
    async def _join(self, timeout: float | None) -> None:
        """Join (``timeout`` None: until a server answers, with back-off) and late-join."""
        control = self._control
        assert control is not None
        started = self.clock()
        address = self.config.control_address
        self._joining = JoinAttempt(self.session)
        welcome = await self._joining.run(lambda datagram: control.send([datagram], address),
                                          address, timeout, self.config.join_retry, self.clock,
                                          None if timeout is not None
                                          else self.config.rejoin_backoff)
        self.stats.join_latency = self.clock() - started
        await self._late_join(welcome)

    async def _late_join(self, welcome: WelcomePdu) -> None:
        """Session group first (events buffer), snapshot, then the cell groups."""
        self.recovery.reset()
        self.remote.reset()
        if self.world is None or self._world_hash != welcome.world_hash:
            self.world = await asyncio.to_thread(match_world, welcome.world_hash,
                                                 self.config.world)
            self._world_hash = welcome.world_hash
        self.membership = CellMembership(welcome.group_plan, self.config.view_radius,
                                         self.config.margin_cells, self.world.building)
        self.probe.stop()
        try:
            if self.session.multicast:
                await self._join_group(self.config.session_group, self.config.session_port)
            await self._resync()
            await self._follow_focus(force=True)
        except _RelayNeeded as why:
            await self._switch_to_relay(str(why))
            return
        if self.session.multicast:
            self.probe.start(self.clock())

    async def _join_group(self, group: str, port: int) -> None:
        try:
            await self._groups.join(group, port)
        except OSError as exc:  # no multicast route, an interface without multicast, ...
            where = f"{group}:{port} on {self.config.interface}"
            if self.config.multicast == "on":
                raise MulticastUnavailable(f"cannot join multicast group {where}: {exc}"
                                           ) from exc
            raise _RelayNeeded(f"joining {where} failed: {exc}") from exc

    async def _switch_to_relay(self, reason: str) -> None:
        """Leave this session and join again asking the server to relay by unicast."""
        self.relay_reason = reason
        self.stats.relay_fallbacks += 1
        host, port = self.config.control_address
        self.log.warning("multicast_fallback", client=self.config.name, reason=reason,
                         server=f"{host}:{port}", interface=self.config.interface,
                         now="unicast relay")
        if self.session.joined:
            with contextlib.suppress(OSError, ClientError):
                await self._send_raw(self.session.leave_datagram("multicast unavailable"))
            self.session.forget()
        self.session.multicast = False
        self.probe.stop()
        await self._groups.aclose()
        self.remote.reset()
        self.recovery.reset()
        await self._join(self.config.join_timeout)

    async def _resync(self) -> None:
        welcome = self._require_welcome()
        self.recovery.begin_resync()
        started = self.clock()
        snapshot = await fetch_snapshot(welcome.world_url, self.session.snapshot_request(),
                                        self.config.snapshot_timeout)
        now = self.clock()
        self.stats.snapshot_latency = now - started
        self.stats.snapshot_entities = snapshot.entities
        self.remote.reset()
        if len(snapshot.states):
            self.remote.apply_states(now, snapshot.states)
        self.remote.set_owners(snapshot.owners)
        avatar = self.avatar_key
        if avatar is not None:
            row = self.remote.table.rows([avatar])[0]
            if row >= 0:
                self.focus = self.remote.table.state.position[row].copy()
        for _, event in self.recovery.start(snapshot.channels):
            self._deliver(event)

    def _listen(self, receiver: MulticastReceiver) -> None:
        self._spawn(self._pump(receiver, unicast=False))

    async def _follow_focus(self, force: bool = False) -> None:
        """Move the cell-group memberships with the focus; tell the server our interest."""
        if self.membership is None or self.session.welcome is None:
            return
        avatar = self.avatar_key
        if avatar is not None:
            row = self.remote.table.rows([avatar])[0]
            if row >= 0:
                own = self.remote.table.state.take(np.array([row]))
                self.focus = own.at(self.clock())[0][0]
        change = self.membership.update(self.focus)
        if self.session.multicast:
            for group, port in change.joins:
                await self._join_group(group, port)
            for group, port in change.leaves:
                self._groups.leave(group, port)
        if change or force:
            await self.send([self._interest(change.subscribed)])

    def _interest(self, groups: tuple[int, ...]) -> InterestPdu:
        welcome = self._require_welcome()
        me = welcome.avatar or EntityId(welcome.site, welcome.application, 0)
        radius = self.config.view_radius
        return InterestPdu(entity_id=me,
                           media=(MediumInterest("visual", radius, radius, radius),),
                           cells=groups[:1024])

    # ---------------------------------------------------------------- receiving
    def _spawn(self, coroutine) -> None:
        task = asyncio.get_running_loop().create_task(coroutine)
        self._tasks.add(task)
        task.add_done_callback(self._task_done)

    def _task_done(self, task: asyncio.Task[None]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None and self.failure is None:
            self.failure = task.exception()

    async def _pump(self, endpoint: UdpEndpoint | MulticastReceiver, unicast: bool) -> None:
        group = None if unicast else endpoint.config.group
        while True:
            try:
                data, sender, arrived = await endpoint.recv_stamped()
            except TransportError:
                if endpoint.closed:
                    return
                continue  # an ICMP error from an earlier send; the socket still works
            if unicast:
                if sender != self.config.control_address:
                    self.reader.drops["foreign_sender"] += 1
                    continue
            else:
                opened = self._open_multicast(data, sender, group)
                if opened is None:
                    continue
                data = opened
            self._on_datagram(data, unicast, arrived)

    def _open_multicast(self, data: bytes, sender: Address, group: str | None) -> bytes | None:
        """A group datagram's PDUs if it is the server's: from the Welcome's event source,
        and with a group key, sealed under it (trailer stripped); None (counted) if not.
        Between sessions nothing on the groups is for this client."""
        if not self.session.joined:
            return None
        trust = self.session.trust
        if sender != (trust.source or self.config.control_address):
            self.reader.rejects.reject("foreign_multicast", source=f"{sender[0]}:{sender[1]}")
            return None
        try:
            return trust.open(data, group)
        except GroupAuthError as exc:
            self.reader.rejects.reject(f"group_{exc.reason}", group=group)
            return None

    def _on_datagram(self, data: bytes, unicast: bool, arrived: float | None = None) -> None:
        """One datagram; ``arrived`` is when it reached the socket (``time.monotonic()``)."""
        parsed = self.reader.read(data)
        if parsed is None:
            return
        now = self.clock()
        self.stats.count_received(now, parsed.pdus, len(data))
        if unicast:
            self.session.heard(now)
        else:
            self.probe.hear()
        if parsed.states is not None and self.session.joined:
            self.remote.apply_states(now, parsed.states)
        for event in parsed.events:
            if isinstance(event.pdu, StopFreezePdu):
                if self.recovery.in_window(event.channel, event.sequence):
                    self._server_stopped("Stop/Freeze")
                    return
                self.reader.drops["stop_freeze_out_of_window"] += 1
                continue
            if not self.session.joined:
                continue
            for pdu in self.recovery.receive(event.channel, event.sequence, event.pdu, now):
                self._deliver(pdu)
        for pdu in parsed.others:
            self._on_control(pdu, now)

    def _on_control(self, pdu: AnyPdu, now: float) -> None:
        if isinstance(pdu, WelcomePdu | JoinChallengePdu):
            if self._joining is not None:
                self._joining.take(pdu, now)
        elif isinstance(pdu, HeartbeatPdu):
            self.session.accept_heartbeat(pdu, now)
        elif isinstance(pdu, GroupKeyPdu):
            if not self.session.accept_group_key(pdu):
                self.reader.drops["group_key_refused"] += 1
        elif isinstance(pdu, GonePdu):
            self.recovery.gone(pdu.channel, pdu.first_available)
        elif isinstance(pdu, StopFreezePdu):
            self._server_stopped("Stop/Freeze")
        elif isinstance(pdu, LeavePdu):
            if self.session.joined and pdu.session_token == self.session.token:
                self._server_stopped(f"dropped by the server: {pdu.reason}")
        else:
            self._deliver(pdu)

    def _deliver(self, pdu: AnyPdu) -> None:
        self.remote.apply_event(pdu)
        for listener in self.listeners:
            listener(pdu)

    # ---------------------------------------------------------------- upkeep
    def _server_stopped(self, why: str) -> None:
        """Forget the world and rejoin in the background (the server may be restarting),
        naming the old session so the server ends it at once. The rejoin never gives up:
        a client outlives any Stop/Freeze, waiting (bounded back-off) for a server."""
        if not self.session.joined:
            return
        self.last_stop_reason = why
        self.session.forget()
        self.remote.reset()
        self.recovery.reset()
        self.stats.rejoins += 1
        if self._busy is not None:
            self._busy.cancel()
        self._busy = asyncio.get_running_loop().create_task(self._join(None))
        self._busy.add_done_callback(self._task_done)

    async def _maintain(self) -> None:
        while True:
            await asyncio.sleep(self.config.maintenance_interval)
            if not self.session.joined:
                continue
            now = self.clock()
            # due also during a slow late join or resync, or the server drops the session
            # before its snapshot has arrived
            heartbeat = self.session.heartbeat_datagram_due(now)
            if heartbeat is not None:
                await self._send_raw(heartbeat)
            if self._busy is not None and not self._busy.done():
                continue
            try:
                await self._upkeep(now)
            except NotJoined:
                continue  # a Stop/Freeze ended the session while this pass was sending

    async def _upkeep(self, now: float) -> None:
        """One maintenance pass of a joined, idle session; its sends raise
        :class:`NotJoined` once a Stop/Freeze has ended the session meanwhile."""
        if self.session.server_lost(now):
            self._server_stopped("server silent past its time-out")
            return
        nacks = self.recovery.poll(now)
        if nacks:
            await self.send(nacks)
        if self.recovery.resync_needed:
            self.stats.resyncs += 1
            self._busy = asyncio.get_running_loop().create_task(self._resync())
            self._busy.add_done_callback(self._task_done)
            return
        self.remote.expire(now)
        try:
            self._check_multicast(now)
            await self._follow_focus()
        except _RelayNeeded as why:
            self._busy = asyncio.get_running_loop().create_task(
                self._switch_to_relay(str(why)))
            self._busy.add_done_callback(self._task_done)

    def _check_multicast(self, now: float) -> None:
        """Raise :class:`_RelayNeeded` when the probe finds the joined groups silent."""
        if self.config.multicast != "auto" or not self.session.multicast or not self.probe.pending:
            return  # checked once per session: nothing to compute once multicast was heard
        position = self.remote.table.state.position
        in_view = bool(len(position)) and bool(
            (np.linalg.norm(position - self.focus, axis=1) <= self.config.view_radius).any())
        if self.probe.overdue(now, due=self.session.rtt is not None and in_view):
            groups = len(self._groups.joined)
            raise _RelayNeeded(f"nothing on {groups} joined multicast groups for "
                               f"{self.probe.window:g} s while the server answers by unicast")


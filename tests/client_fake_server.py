"""A small in-test server that speaks docs/SESSION_PROTOCOL.md, for the client tests.

It is not dve's server: no physics, entities move in straight lines at constant velocity.
Its rules are the protocol's own machines (``dve.protocol.session``: the session table, the
control receive rules, the Nack answer, the late-join frames). It answers Join with
Welcome (the same one for a repeated nonce), echoes Heartbeats, checks every AuthTrailer,
serves the TCP snapshot, sequences its events on the session group (and can "lose" chosen
ones), answers Nacks from its history or with Gone, relays chat as an event and publishes
Entity State to each entity's cell group.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from dve.interest_mgmt.grid import GridSpec
from dve.interest_mgmt.groups import GroupPool
from dve.protocol.batch import ESPDU_SIZE, EntityStateBatch, encode_entity_states
from dve.protocol.bundle import bundle_fixed
from dve.protocol.codec import AnyPdu
from dve.protocol.event_datagram import event_datagram
from dve.protocol.extension import (
    AvatarControlPdu,
    EventSequencePdu,
    ForceFeedbackPdu,
    GroupPlan,
    HapticStatePdu,
    HeartbeatPdu,
    InterestPdu,
    JoinPdu,
    LeavePdu,
    NackPdu,
    TrackerStatePdu,
    WelcomePdu,
)
from dve.protocol.frames import FRAME_LENGTH
from dve.protocol.pdus import RemoveEntityPdu, SignalPdu, StopFreezePdu
from dve.protocol.records import EntityId
from dve.protocol.session.auth import RateLimit
from dve.protocol.session.keys import entity_key, owner_rows
from dve.protocol.session.late_join import LateJoinHeader, late_join_frames
from dve.protocol.session.nack import MappedWindow, answer_nack
from dve.protocol.session.receive import Anonymous, ControlReceiver, Rejected
from dve.protocol.session.sessions import Session, SessionTable
from dve.protocol.transport import MulticastConfig, MulticastSender, UdpEndpoint

SITE = 1
APP = 1
CELL = 25.0
PLAN = GroupPlan(cell_size=CELL, group_base="239.255.1.0", group_count=256, port=3000)
SESSION_GROUP = "239.255.0.1"
UNLIMITED = RateLimit(1e9, 1e12, 0.0)


@dataclass
class FakeWorld:
    """Entities moving at constant velocity (struct of arrays)."""

    ids: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint16))
    position: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    markings: list[bytes] = field(default_factory=list)

    def add(self, entity: EntityId, position, velocity=(0.0, 0.0, 0.0), marking=b"") -> None:
        self.ids = np.vstack((self.ids, np.array([entity], np.uint16)))
        self.position = np.vstack((self.position, np.array([position], float)))
        self.velocity = np.vstack((self.velocity, np.array([velocity], float)))
        self.markings.append(marking)

    def remove(self, entity: EntityId) -> None:
        keep = ~(self.ids == np.array(entity, np.uint16)).all(axis=1)
        self.ids, self.position, self.velocity = (
            self.ids[keep],
            self.position[keep],
            self.velocity[keep],
        )
        self.markings = [m for m, k in zip(self.markings, keep, strict=True) if k]

    def row(self, entity: EntityId) -> int:
        rows = np.flatnonzero((self.ids == np.array(entity, np.uint16)).all(axis=1))
        return int(rows[0]) if rows.size else -1

    def batch(self) -> EntityStateBatch:
        batch = EntityStateBatch.zeros(len(self.ids))
        batch.entity_id[:] = self.ids
        batch.location[:] = self.position
        batch.linear_velocity[:] = self.velocity
        batch.marking[:] = self.markings
        return batch


class FakeServer:
    """Start with ``await FakeServer.start()``; ``await server.close()`` at the end."""

    def __init__(self) -> None:
        self.world = FakeWorld()
        #: Its sessions; a session's avatar is its Welcome's (``session.welcome.avatar``).
        self.sessions = SessionTable()
        self.history: dict[int, bytes] = {}  # sequence -> event + EventSequence bytes
        self.sequence = 0
        self.first_available = 1
        self.rejects: Counter[str] = Counter()
        self.received: list[AnyPdu] = []
        self.nacks: list[NackPdu] = []
        self.hold_snapshot = asyncio.Event()
        self.hold_snapshot.set()
        self.snapshot_requests = 0
        self.haptic_states = 0
        self.feedback_force = (0.0, 0.0, 1.0)
        self.pool = GroupPool("239.255.1.0/24", port=PLAN.port)
        self.grid = GridSpec(CELL)
        self._next_app = 10
        self._next_entity = 100
        self._tasks: list[asyncio.Task] = []

    @classmethod
    async def start(cls, control_port: int = 0, snapshot_port: int = 0) -> FakeServer:
        self = cls()
        self.control = await UdpEndpoint.open(control_port)
        self.sender = await MulticastSender.open(MulticastConfig(group=SESSION_GROUP))
        self.snapshot_server = await asyncio.start_server(
            self._serve_snapshot, "127.0.0.1", snapshot_port
        )
        self.snapshot_port = self.snapshot_server.sockets[0].getsockname()[1]
        self._tasks.append(asyncio.create_task(self._control_loop()))
        return self

    @property
    def control_port(self) -> int:
        return self.control.local_address[1]

    async def close(self, stop_freeze: bool = True) -> None:
        if stop_freeze:
            await self.announce(StopFreezePdu(reason=1))
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self.snapshot_server.close()
        await self.snapshot_server.wait_closed()
        await self.control.aclose()
        await self.sender.aclose()

    # ---------------------------------------------------------------- publishing
    async def publish_states(self, dt: float = 0.0) -> None:
        """Advance the world by ``dt`` and send every entity to its cell group."""
        self.world.position += self.world.velocity * dt
        if not len(self.world.ids):
            return
        groups = self.pool.group_of_cells(self.grid.cells_of(self.world.position))
        block = encode_entity_states(self.world.batch())
        for group in np.unique(groups):
            rows = np.flatnonzero(groups == group)
            part = b"".join(block[r * ESPDU_SIZE : (r + 1) * ESPDU_SIZE] for r in rows)
            address, _ = self.pool.endpoint(int(group))
            await self.sender.send(bundle_fixed(part, ESPDU_SIZE), address)

    async def announce(self, pdu: AnyPdu, lose: bool = False) -> int:
        """Sequence an event and multicast it on the session group (unless ``lose``)."""
        self.sequence += 1
        datagram = event_datagram(pdu.encode(), EventSequencePdu(channel=0, sequence=self.sequence))
        self.history[self.sequence] = datagram
        if not lose:
            await self.sender.send([datagram])
        return self.sequence

    def tick_every(self, period: float) -> None:
        """Publish every entity every ``period`` seconds in the background."""

        async def ticking() -> None:
            while True:
                await asyncio.sleep(period)
                await self.publish_states(period)

        self._tasks.append(asyncio.create_task(ticking()))

    def forget_history_before(self, sequence: int) -> None:
        self.first_available = sequence
        for seq in [s for s in self.history if s < sequence]:
            del self.history[seq]

    def spawn(self, position, velocity=(0.0, 0.0, 0.0), marking=b"") -> EntityId:
        self._next_entity += 1
        entity = EntityId(SITE, APP, self._next_entity)
        self.world.add(entity, position, velocity, marking)
        return entity

    # ---------------------------------------------------------------- control port
    async def _control_loop(self) -> None:
        """The session protocol's own receive rules (ControlReceiver), then dispatch."""
        receiver = ControlReceiver(self.sessions)
        while True:
            data, address = await self.control.recv()
            verdict = receiver.receive(data, address, 0.0)
            if isinstance(verdict, Rejected):
                self.rejects[verdict.reason] += 1
            elif isinstance(verdict, Anonymous):
                if isinstance(verdict.pdu, JoinPdu):
                    await self._join(verdict.pdu, address)
                else:
                    self.rejects["needs_session"] += 1
            else:
                for pdu in verdict.pdus:
                    self.received.append(pdu)
                    await self._handle(verdict.session, pdu)

    async def _join(self, join: JoinPdu, address: tuple[str, int]) -> None:
        session = self.sessions.by_nonce(address, join.nonce)
        if session is None:
            self._next_app += 1
            session = self.sessions.create(join.nonce, join.client_name, address,
                                           join.multicast, 0.0, UNLIMITED)
            session.application = self._next_app
            avatar = None
            if join.wants_avatar:
                avatar = self.spawn((0.0, 0.0, 0.0), marking=join.client_name.encode()[:11])
            session.welcome = WelcomePdu(
                nonce=join.nonce,
                session_token=session.token,
                site=SITE,
                application=self._next_app,
                avatar=avatar,
                group_plan=PLAN,
                world_hash="0" * 64,
                world_url=f"tcp://127.0.0.1:{self.snapshot_port}",
                simulation_time=0.0,
                heartbeat_interval=0.2,
                timeout=2.0,
                event_source="{}:{}".format(*self.sender.local_address),
            )
        assert session.welcome is not None
        await self.control.send([session.welcome.encode()], address)

    async def _handle(self, client: Session, pdu: AnyPdu) -> None:
        assert client.welcome is not None
        avatar = client.welcome.avatar
        if isinstance(pdu, HeartbeatPdu):
            await self.control.send([pdu.encode()], client.address)
        elif isinstance(pdu, LeavePdu):
            self.sessions.drop(client, 0.0)
            if avatar is not None:
                self.world.remove(avatar)
                await self.announce(RemoveEntityPdu(receiving_id=avatar))
        elif isinstance(pdu, NackPdu):
            self.nacks.append(pdu)
            window = MappedWindow(self.history, self.first_available, self.sequence)
            answer = answer_nack(window, 0, pdu.ranges)
            replies = answer.datagrams + ([answer.gone.encode()] if answer.gone else [])
            if replies:
                await self.control.send(replies, client.address)
        elif isinstance(pdu, AvatarControlPdu) and avatar is not None:
            row = self.world.row(avatar)
            if row >= 0:
                self.world.velocity[row] = pdu.velocity
        elif isinstance(pdu, TrackerStatePdu) and avatar is not None:
            head = next((s for s in pdu.sensors if s.sensor == 0 and not s.lost), None)
            row = self.world.row(avatar)
            if head is not None and row >= 0:
                self.world.position[row] = head.position
                self.world.velocity[row] = head.linear_velocity or (0.0, 0.0, 0.0)
        elif isinstance(pdu, HapticStatePdu):
            self.haptic_states += 1
            await self.control.send([ForceFeedbackPdu(
                entity_id=pdu.entity_id, force=self.feedback_force,
                contact_point=pdu.tool_position, contact_normal=(0.0, 0.0, 1.0),
                stiffness=400.0, damping=1.0, timestamp=pdu.timestamp).encode()],
                client.address)
        elif isinstance(pdu, SignalPdu):
            await self.announce(pdu)
        elif isinstance(pdu, InterestPdu):
            client.interest_groups = frozenset(int(c) for c in pdu.cells)

    # ---------------------------------------------------------------- snapshot port
    async def _serve_snapshot(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        try:
            (length,) = FRAME_LENGTH.unpack(await reader.readexactly(FRAME_LENGTH.size))
            token = await reader.readexactly(length)
            if self.sessions.get(token) is None:
                return
            self.snapshot_requests += 1
            await self.hold_snapshot.wait()
            owners = owner_rows({entity_key(s.welcome.avatar): (SITE, s.application)
                                 for s in self.sessions
                                 if s.welcome and s.welcome.avatar is not None})
            header = LateJoinHeader(0.0, "0" * 64, {0: self.sequence}, len(self.world.ids),
                                    owners)
            states = encode_entity_states(self.world.batch()) if len(self.world.ids) else b""
            writer.writelines(late_join_frames(header, states))
            await writer.drain()
        finally:
            writer.close()

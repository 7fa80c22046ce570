"""The authoritative server's state and what happens to it: sessions, intents, events, ticks.

Sans-I/O: every method takes ``now`` and returns or queues datagrams in :class:`Outbox`;
the daemon's tick loop owns the sockets and the clock. That keeps one tick a plain function
call, which is what the benchmark and the unit tests drive.
"""

from __future__ import annotations

import collections
import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dve.interest_mgmt.building import Building, building_from_world
from dve.protocol.batch import ESPDU_SIZE
from dve.protocol.codec import AnyPdu
from dve.protocol.enums import (
    AcknowledgeFlag,
    AcknowledgeResponseFlag,
    CollisionType,
    EntityKind,
    StopFreezeReason,
    TransferRole,
)
from dve.protocol.extension import (
    GonePdu,
    HapticStatePdu,
    HeartbeatPdu,
    NackPdu,
    StatusReportPdu,
    TrackerSensor,
    TrackerStatePdu,
    WelcomePdu,
)
from dve.protocol.header import PduHeader, dis_timestamp, with_timestamp
from dve.protocol.late_join_request import SnapshotRequestError, parse_snapshot_request
from dve.protocol.pdus import (
    AcknowledgePdu,
    CollisionPdu,
    CreateEntityPdu,
    EntityStatePdu,
    RemoveEntityPdu,
    SignalPdu,
    StopFreezePdu,
    TransferOwnershipPdu,
)
from dve.protocol.records import EntityId, EventId, Vector3Float
from dve.protocol.session.auth import RateLimit, TokenBucket
from dve.protocol.session_bodies import HAND_RADIUS
from dve.protocol.transport import Address
from dve.server.avatars import AvatarTable, heading
from dve.server.config import ServerSettings
from dve.server.entities import EntityLimitError, EntityTable, Identity, Thresholds
from dve.server.group_keys import GroupKeySchedule
from dve.server.haptic_tools import HapticTools
from dve.server.late_join import late_join_frames
from dve.server.metrics import ServerMetrics
from dve.server.ownership import Ownership
from dve.server.publishing import Outgoing, Publisher, group_plan, interest_config
from dve.server.reliability import SESSION_CHANNEL, EventChannel
from dve.server.sessions import Session, SessionLimitError, SessionTable
from dve.sim import (
    BodyKind,
    LoadedWorld,
    StepResult,
    load_default_world,
    load_world,
    sphere,
    step,
)
from dve.sim.dead_reckoning.models import DRState
from dve.sim.dead_reckoning.publisher import PublishDecision
from dve.sim.orientation import euler_to_quat
from dve.sim.physics.events import CollisionEvents

#: Where avatars appear: rows of slots along the yard, one slot per site, further rows
#: southwards (-y), so hundreds of avatars never stand inside each other (overlapping
#: capsules cost the physics a contact pair each, every tick).
SPAWN_ORIGIN = np.array([2.0, -6.0, 0.9])
SPAWN_SPACING = 1.5
SPAWN_SLOTS = 16
SPAWN_ROWS = 64
#: Tracker sensors that drive hand bodies, and every sensor id a TrackerState may name
#: (a PDU holds at most 64 sensors; ``dve tracker`` numbers them from 0).
HAND_SENSORS = (1, 2)
TRACKER_SENSOR_IDS = range(64)
#: Metres (or m/s) from the origin beyond which client input is refused, and the speed
#: past which a body is removed (positions: the world's boundary, ``LoadedWorld.boundary``).
WORLD_LIMIT = 1.0e5


@dataclass
class Outbox:
    """Datagrams a tick produced: per multicast group, per unicast address, events."""

    multicast: list[tuple[Address, list[bytes], int]] = field(default_factory=list)
    unicast: list[tuple[Address, list[bytes]]] = field(default_factory=list)
    events: list[bytes] = field(default_factory=list)
    #: PDUs queued outside ``multicast`` by type (events, replies, relayed), for the metrics
    kinds: collections.Counter[str] = field(default_factory=collections.Counter)
    #: The DIS timestamp given to replies built without one (the extension PDUs)
    timestamp: int = 0

    def reply(self, address: Address, *pdus: AnyPdu) -> None:
        self.unicast.append((address, [b"".join(self._stamped(p) for p in pdus)]))
        self.kinds.update(type(p).__name__ for p in pdus)

    def _stamped(self, pdu: AnyPdu) -> bytes:
        encoded = pdu.encode()
        return encoded if pdu.header.timestamp else with_timestamp(encoded, self.timestamp)

    def event(self, datagram: bytes, pdu: AnyPdu) -> None:
        self.events.append(datagram)
        self.kinds[type(pdu).__name__] += 1

    def relay(self, address: Address, datagrams: list[bytes]) -> None:
        """Entity State bundles (ESPDUs only) by unicast to a relayed client."""
        if datagrams:
            self.unicast.append((address, datagrams))
            self.kinds["EntityStatePdu"] += sum(len(d) for d in datagrams) // ESPDU_SIZE

    def extend(self, other: Outbox) -> None:
        """Append another outbox's datagrams (sent after this one's)."""
        self.multicast.extend(other.multicast)
        self.unicast.extend(other.unicast)
        self.events.extend(other.events)
        self.kinds.update(other.kinds)


NO_DECISION = PublishDecision(np.zeros(0, np.int64), np.zeros(0, np.uint8), DRState.empty(0))


def joined_decisions(a: PublishDecision, b: PublishDecision) -> PublishDecision:
    """Two decisions of one tick about different rows, as one."""
    if not len(a.rows):
        return b
    state = DRState(**{name: np.concatenate((column, getattr(b.state, name)))
                       for name, column in a.state.fields().items()})
    return PublishDecision(np.concatenate((a.rows, b.rows)),
                           np.concatenate((a.reasons, b.reasons)), state)


class OutOfWorld(ValueError):
    """A client's value lies outside the world's bounds (``WORLD_LIMIT``)."""


def _check_within(vector: tuple[float, ...], what: str) -> None:
    if max(abs(x) for x in vector) > WORLD_LIMIT:
        raise OutOfWorld(f"{what} {tuple(vector)} beyond {WORLD_LIMIT} m")


class InvalidSensor(ValueError):
    """A TrackerState names a sensor id outside ``TRACKER_SENSOR_IDS``."""


def _tracked_sensor(sensor: TrackerSensor) -> bool:
    """Whether a report drives a body: sensor 0 the avatar, 1 and 2 its hands. Ids up to
    63 (a tracker with more sensors) are ignored; any other id is refused, so a client can
    never make more than two hand bodies."""
    if sensor.sensor not in TRACKER_SENSOR_IDS:
        raise InvalidSensor(f"sensor id {sensor.sensor} outside 0..{TRACKER_SENSOR_IDS[-1]}")
    return not sensor.lost and sensor.sensor <= max(HAND_SENSORS)


def load_server_world(path: str | None) -> tuple[LoadedWorld, str]:
    """The world and the SHA-256 of its file's bytes (the embedded world without a path)."""
    loaded = load_default_world() if path is None else load_world(path)
    return loaded, hashlib.sha256(Path(loaded.source).read_bytes()).hexdigest()


class Server:
    """Everything the server knows, driven by inbound PDUs and ticks."""

    def __init__(self, settings: ServerSettings, loaded: LoadedWorld, world_hash: str,
                 metrics: ServerMetrics | None = None, first_sequence: int = 1) -> None:
        self.settings = settings
        self.loaded = loaded
        self.world = loaded.world
        self.world_hash = world_hash
        self.metrics = metrics or ServerMetrics()
        self.identity = Identity(settings.site, settings.application, settings.exercise)
        self.table = EntityTable(self.world, self.identity, Thresholds(
            settings.dr_position_threshold, math.radians(settings.dr_orientation_threshold),
            settings.dr_heartbeat, settings.dr_adaptive))
        self.ownership = Ownership(self.world)
        self.avatars = AvatarTable()
        self.haptics = HapticTools()
        self.sessions = SessionTable(self.table.thresholds.entity_timeout)
        self.events = EventChannel(SESSION_CHANNEL, settings.recovery_window, settings.exercise,
                                   first_sequence)
        #: Nack answers of all sessions together (each session has its own bucket too).
        self.recovery_budget = TokenBucket(settings.recovery_total_bytes_per_s, 0.0)
        building: Building | None = building_from_world(loaded) if loaded.rooms else None
        self.interest = interest_config(settings.cell_size, settings.grid_pool,
                                        settings.room_pool, settings.port)
        self.publisher = Publisher(self.interest, building)
        self.relay_bodies = np.zeros(0, np.int64)
        self.relay_sessions: list[Session] = []  # relayed by their avatar's interest
        #: The rows :meth:`advance` published early and their datagrams, for :meth:`publish`
        self._early: tuple[PublishDecision, list[Outgoing]] = (NO_DECISION, [])
        self.group_relays: list[Session] = []  # relayed by the groups they name (no avatar)
        self.pending = Outbox(timestamp=self._header().timestamp)
        #: Where the late-join snapshot is served (the daemon sets the bound port).
        self.world_url = f"tcp://{settings.iface}:{settings.snapshot_port}"
        #: ``HOST:PORT`` the multicast leaves from (the daemon sets its sender's address).
        self.event_source = ""
        #: With a secret, the multicast group keys (the tick loop seals with them).
        self.group_keys = (GroupKeySchedule(settings.secret.encode(), settings.group_key_rotation)
                           if settings.secret else None)
        self._request_id = 0
        self._count_entities()

    # ------------------------------------------------------------------ identities
    @property
    def server_id(self) -> EntityId:
        return EntityId(self.identity.site, self.identity.application, 0)

    def client_id(self, session: Session) -> EntityId:
        return EntityId(session.site, session.application, 0)

    def _next_request(self) -> int:
        self._request_id = (self._request_id + 1) & 0xFFFFFFFF
        return self._request_id

    def _header(self) -> PduHeader:
        return PduHeader(exercise_id=self.identity.exercise,
                         timestamp=dis_timestamp(self.world.time % 3600.0, absolute=False))

    def emit(self, pdu: AnyPdu) -> None:
        """Sequence an event PDU and queue it for the session group."""
        self.pending.event(self.events.emit(pdu), pdu)

    # ------------------------------------------------------------------ sessions
    def join(self, nonce: int, name: str, address: Address, wants_avatar: bool, multicast: bool,
             now: float, previous_token: bytes = b"") -> WelcomePdu:
        """Welcome a client; a repeated Join (its Welcome was lost) gets the same Welcome.

        ``previous_token`` names the session the client held before this rejoin: it ends
        now (if it was used from the same IP) instead of lingering until its time-out.
        Raises :class:`SessionLimitError` when the server is full of sessions that are not
        pending, :class:`EntityLimitError` when no entity number is free for the avatar.
        """
        existing = self.sessions.by_nonce(address, nonce)
        if existing is not None and existing.welcome is not None:
            return existing.welcome
        if previous_token:
            self._end_previous(previous_token, address, now)
        if wants_avatar and not self.table.can_add():
            raise EntityLimitError("no DIS entity number is free for an avatar")
        self._make_room(now)
        s = self.settings
        session = self.sessions.create(nonce, name, address, multicast, now,
                                       RateLimit(s.rate_pdus, s.rate_bytes, now))
        avatar_entity = None
        if wants_avatar:
            slot = (session.site - 2) % (SPAWN_SLOTS * SPAWN_ROWS)
            row, column = divmod(slot, SPAWN_SLOTS)
            spawn = SPAWN_ORIGIN + SPAWN_SPACING * np.array([column, -row, 0.0])
            session.avatar = self.table.add_avatar(spawn, name)
            self.avatars.add(session.avatar)
            avatar_entity = self.table.entity_id(session.avatar)
            self._announce_created(session.avatar)
        if not multicast and session.avatar is not None:
            self.relay_sessions.append(session)
            self._update_relay()
        elif not multicast:
            self.group_relays.append(session)
        session.welcome = WelcomePdu(
            nonce=nonce, session_token=session.token, site=session.site,
            application=session.application, avatar=avatar_entity,
            group_plan=group_plan(self.interest), world_hash=self.world_hash,
            world_url=self.world_url, simulation_time=self.world.time,
            heartbeat_interval=s.heartbeat_interval, timeout=s.timeout,
            event_source=self.event_source, **self._group_key_fields(session.token),
        )
        self._count_entities()
        return session.welcome

    def _make_room(self, now: float) -> None:
        """Room for one more session: while the server is full or too many sessions are
        pending, the oldest pending one ends (a Join never followed up holds no slot)."""
        s = self.settings
        while len(self.sessions) >= s.max_clients or self.sessions.pending_count >= s.max_pending:
            oldest = self.sessions.oldest_pending()
            if oldest is None:
                raise SessionLimitError(f"{s.max_clients} clients already joined")
            self.leave(oldest, "pending_evicted", now)

    def _end_previous(self, token: bytes, address: Address, now: float) -> None:
        """End the session a rejoining client names, if it was used from the same IP."""
        old = self.sessions.get(token)
        if old is None:
            return
        if old.address[0] != address[0]:
            self.metrics.reject("previous_token_foreign")
            return
        self.leave(old, "rejoined", now)

    def leave(self, session: Session, reason: str, now: float) -> None:
        """Drop a session and everything it held: give back its objects, remove and announce
        its hands, its haptic tool and its avatar. A session already gone is left alone."""
        if self.sessions.get(session.token) is not session:
            return
        self.sessions.drop(session, now)
        for body in sorted(session.owned):
            if self.ownership.release(body, session.site):
                self._announce_owner(body, self.server_id)
        session.owned.clear()
        if session in self.relay_sessions:
            self.relay_sessions.remove(session)
            self._update_relay()
        if session in self.group_relays:
            self.group_relays.remove(session)
        bodies = list(session.hands.values())
        for body in bodies:
            self.avatars.remove(body)
        tool = self.haptics.drop(session.token)
        if tool is not None:
            bodies.append(tool)
        if session.avatar is not None:
            self.avatars.remove(session.avatar)
            bodies.append(session.avatar)
        self._remove_announced(bodies)
        self.metrics.totals[f"left_{reason}"] += 1

    def expire(self, now: float) -> list[Session]:
        """End silent sessions, and pending ones past ``pending_timeout``."""
        s = self.settings
        expired = self.sessions.expired(now, s.timeout, s.pending_timeout)
        for session in expired:
            self.leave(session, "pending_timeout" if session.pending else "timeout", now)
        return expired

    def heartbeat(self, session: Session, pdu: HeartbeatPdu) -> list[AnyPdu]:
        """The echo, and the group keys the client's heartbeat shows it lacks."""
        echo = HeartbeatPdu(session_token=session.token, sequence=pdu.sequence,
                            sent_time=pdu.sent_time)
        if self.group_keys is None:
            return [echo]
        return [echo, *self.group_keys.updates(session.token, pdu.group_key_id)]

    def _group_key_fields(self, token: bytes) -> dict[str, object]:
        """The Welcome's group key, wrapped for the session ``token`` (none without a secret)."""
        if self.group_keys is None:
            return {}
        key = self.group_keys.wrapped(token)
        return {"group_key_id": key.group_key_id, "group_key": key.group_key}

    def _announce_created(self, body: int) -> None:
        self.emit(CreateEntityPdu(header=self._header(), originating_id=self.server_id,
                                  receiving_id=self.table.entity_id(body),
                                  request_id=self._next_request()))
        self._count_entities()

    def _update_relay(self) -> None:
        self.relay_bodies = np.array([s.avatar for s in self.relay_sessions], np.int64)

    def _count_entities(self) -> None:
        kinds = np.bincount(self.world.kind, minlength=3)
        for name, value in zip(("static", "dynamic", "kinematic"), kinds.tolist(), strict=True):
            self.metrics.entities.labels(name).set(value)
        self.metrics.clients.set(len(self.sessions))

    # ------------------------------------------------------------------ intents
    def avatar_control(self, session: Session, entity: EntityId,
                       velocity: tuple[float, float, float], yaw_rate: float) -> bool:
        body = self.table.body_of(entity)
        if body is None or body != session.avatar:
            return False
        if self.avatars.control(body, velocity, yaw_rate):
            # publish right after the next step: dead reckoning alone would wait until the
            # old motion is a threshold off (up to ~0.7 s at walking speed), and the
            # intent is news its client waits for
            self.table.urgent[self.world.row(body)] = True
        return True

    def tracker_state(self, session: Session, pdu: TrackerStatePdu) -> bool:
        """Sensor 0 drives the avatar, sensors 1 and 2 its hands (made on first report).

        The head sensor gives the avatar its position and only its heading: the body stays
        upright (:func:`~dve.server.avatars.heading`). Its pitch and roll are the head's,
        published as articulated parts; a nod past the threshold publishes right after the
        next step, as an intent does."""
        body = self.table.body_of(pdu.entity_id)
        if body is None or body != session.avatar:
            return False
        used = [sensor for sensor in pdu.sensors if _tracked_sensor(sensor)]
        for sensor in used:  # all checked before any is applied
            _check_within(sensor.position, "tracker position")
        for sensor in used:
            orientation = sensor.orientation
            if sensor.sensor == 0:
                upright = heading(orientation)
                head = self.avatars.track_head(body, orientation, upright)
                driven, orientation = body, tuple(upright)
                row = self.world.row(body)
                self.table.head[row] = (True, head.angles, head.change)
                self.table.urgent[row] |= head.moved
            else:
                driven = session.hands.get(sensor.sensor)
                if driven is None:
                    driven = self.table.add_body(sphere(HAND_RADIUS), sensor.position,
                                                 BodyKind.KINEMATIC, EntityKind.LIFE_FORM,
                                                 f"{session.name[:6]}-hand{sensor.sensor}")
                    session.hands[sensor.sensor] = driven
                    self.avatars.add(driven)
                    self._announce_created(driven)
            self.avatars.track(driven, sensor.position, orientation)
        return True

    def haptic_state(self, session: Session, pdu: HapticStatePdu) -> None:
        """The tool pose drives the session's coupled tool body (made on first report)."""
        _check_within(pdu.tool_position, "tool position")
        created = self.haptics.drive(self.table, session.token, pdu.entity_id,
                                     pdu.tool_position, pdu.tool_orientation)
        if created is not None:
            self._announce_created(created)

    def chat(self, session: Session, pdu: SignalPdu) -> bool:
        """Announce a client's Signal (text chat) as an event, if it speaks as its own avatar;
        stamped with the server's time like every event on the session group."""
        if session.avatar is None or self.table.body_of(pdu.entity_id) != session.avatar:
            return False
        self.emit(pdu.replace(header=self._header()))
        return True

    def owned_state(self, session: Session, pdu: EntityStatePdu) -> bool:
        """Apply an Entity State PDU for an object the client owns; False if it does not."""
        body = self.table.body_of(pdu.entity_id)
        if body is None or body not in session.owned:
            return False
        _check_within(pdu.location, "location")
        _check_within(pdu.linear_velocity, "velocity")
        row = self.world.row(body)
        self.world.position[row] = tuple(pdu.location)
        self.world.linear_velocity[row] = tuple(pdu.linear_velocity)
        self.world.orientation[row] = euler_to_quat(np.array(tuple(pdu.orientation)))
        self.world.wake(body)
        return True

    def transfer(self, session: Session, pdu: TransferOwnershipPdu) -> AcknowledgePdu:
        """Grant, refuse or take back ownership (the Mu3D lock)."""
        body = self.table.body_of(pdu.transfer_entity_id)
        ok, why = False, "unknown_entity" if body is None else "bad_transfer_type"
        if (body is not None and pdu.transfer_type == TransferRole.REQUEST
                and body not in session.owned
                and len(session.owned) >= self.settings.max_owned_per_session):
            why = "owned_limit"  # a bound on what one session can lock away from everyone
        elif body is not None and pdu.transfer_type == TransferRole.REQUEST:
            grant = self.ownership.request(body, session.site)
            ok, why = grant.granted, grant.reason
            if ok and body not in session.owned:
                session.owned.add(body)
                self._announce_owner(body, self.client_id(session))
        elif body is not None and pdu.transfer_type == TransferRole.RELEASE:
            ok, why = self.ownership.release(body, session.site), "not_the_owner"
            if ok:
                session.owned.discard(body)
                self._announce_owner(body, self.server_id)
        if not ok:
            self.metrics.reject(f"ownership_{why}")
        return AcknowledgePdu(header=self._header(), originating_id=self.server_id,
                              receiving_id=self.client_id(session),
                              acknowledge_flag=AcknowledgeFlag.TRANSFER_OWNERSHIP,
                              response_flag=AcknowledgeResponseFlag.ABLE_TO_COMPLY if ok
                              else AcknowledgeResponseFlag.UNABLE_TO_COMPLY,
                              request_id=pdu.request_id)

    def _announce_owner(self, body: int, owner: EntityId) -> None:
        self.emit(TransferOwnershipPdu(
            header=self._header(), originating_id=self.server_id, receiving_id=owner,
            request_id=self._next_request(), required_reliability_service=0,
            transfer_type=TransferRole.ANNOUNCE, transfer_entity_id=self.table.entity_id(body)))

    def nack(self, session: Session, pdu: NackPdu, now: float) -> None:
        """Answer a Nack by unicast to the session's own address (never one a PDU names),
        within the session's recovery budget and the server's: what does not fit now
        waits for the client's next Nack, a gap too large for one burst gets Gone (the
        client re-syncs from the snapshot), so a Nack flood cannot amplify."""
        m = self.metrics
        m.recovery_requests.inc()
        if pdu.channel != SESSION_CHANNEL:
            self.pending.reply(session.address, GonePdu(channel=pdu.channel, first_available=1))
            return
        s = self.settings
        if session.recovery is None:
            session.recovery = TokenBucket(s.recovery_bytes_per_s, now)
        budget = min(session.recovery.available(now), self.recovery_budget.available(now))
        answer = self.events.answer(pdu.ranges, budget, s.recovery_bytes_per_s)
        sent = sum(map(len, answer.datagrams))
        session.recovery.take(sent, now)
        self.recovery_budget.take(sent, now)
        m.recovery_resent.inc(len(answer.datagrams))
        m.recovery_bytes.inc(sent)
        m.recovery_deferred.inc(answer.deferred)
        if answer.datagrams:
            self.pending.unicast.append((session.address, answer.datagrams))
            self.pending.kinds["resent_event"] += len(answer.datagrams)
        if answer.refused:
            m.recovery_refused.inc()
        if answer.gone is not None:
            m.recovery_gone.inc()
            self.pending.reply(session.address, answer.gone)

    def status(self, nonce: int) -> StatusReportPdu:
        p50, p99 = self.metrics.tick_percentiles()
        m = self.metrics
        stats = {"tick_hz": self.settings.tick_hz, "tick_rate": m.rates.get("ticks_per_s", 0.0),
                 "tick_p50_ms": p50 * 1e3, "tick_p99_ms": p99 * 1e3,
                 "entities": float(self.world.count), "clients": float(len(self.sessions)),
                 "simulation_time": self.world.time, "overruns": float(m.totals["overruns"]),
                 "rejects": float(m.totals["rejects"]), "ticks": float(m.totals["ticks"]),
                 "event_sequence": float(self.events.last_sequence)}
        for key in ("pdus_in", "pdus_out", "bytes_in", "bytes_out", "rejects"):
            stats[f"{key}_per_s"] = m.rates.get(f"{key}_per_s", 0.0)
        return StatusReportPdu(nonce=nonce, stats=stats)

    # ------------------------------------------------------------------ the tick
    def tick(self, physics_steps: int = 1, wall: float | None = None) -> Outbox:
        """:meth:`advance` then :meth:`publish`, in one outbox (the daemon sends the two
        parts as they come, so that answers to intents do not wait for the rest)."""
        outbox = self.advance(physics_steps, wall)
        outbox.extend(self.publish(wall))
        return outbox

    def advance(self, physics_steps: int = 1, wall: float | None = None) -> Outbox:
        """Intents, ``physics_steps`` fixed steps, collisions, and the Entity State of the
        avatars whose intents the steps applied (multicast; relayed clients get them with
        :meth:`publish`). Catch-up steps (``physics_steps > 1``) advance physics but
        publish once: rendering work is what an overloaded server skips, never simulated
        time. ``wall`` (the loop's clock) keeps heartbeats on time when simulated time lags.
        """
        dt = self.settings.tick_period
        events = []
        self.haptics.apply(self.world)  # the latest HapticState of each tool
        for _ in range(physics_steps):
            self.avatars.apply(self.world, dt, self.settings.max_avatar_speed)
            result: StepResult = step(self.world, dt)
            if len(result.events):
                events.append(result.events)
            pushed, feedback = self.haptics.contacts(self.world, result, self.world.time)
            self.table.discontinuous[pushed] = True
            for token, pdu in feedback:
                session = self.sessions.get(token)
                if session is not None:
                    self.pending.reply(session.address, pdu)
        for found in events:
            self._collisions(found)
        self._cull()
        outbox = self.take_pending()
        urgent = self.table.publish_urgent(wall)
        early = self.publisher.multicast(
            self.table, urgent, self.publisher.groups_now(self.table, urgent.rows))
        for o in early:
            outbox.multicast.append((o.address, o.datagrams, o.pdus))
        self._early = (urgent, early)
        return outbox

    def publish(self, wall: float | None = None) -> Outbox:
        """Dead reckoning over the whole world, interest management, the multicast groups'
        Entity State and the relays (with the early rows of :meth:`advance`)."""
        outbox = Outbox()
        urgent, early = self._early
        self._early = (NO_DECISION, [])
        decision = self.table.decide(wall)
        self.publisher.set_subscribers(self.world.rows(self.relay_bodies))
        groups = self.publisher.groups(self.table, decision.rows)
        outgoing = self.publisher.multicast(self.table, decision, groups)
        for o in outgoing:
            outbox.multicast.append((o.address, o.datagrams, o.pdus))
        self.metrics.groups.set(len({o.group for o in early + outgoing}))
        self._relay_groups(outbox, early + outgoing)
        if len(self.relay_sessions):
            both = joined_decisions(urgent, decision)
            for session, datagrams in zip(self.relay_sessions,
                                          self.publisher.relay(self.table, both),
                                          strict=True):
                outbox.relay(session.address, datagrams)
        return outbox

    def _relay_groups(self, outbox: Outbox, outgoing: list[Outgoing]) -> None:
        """Relayed clients without an avatar (observers, viewers) have no position for
        interest management to filter by: they get the datagrams of the groups their
        Interest PDU names, as if they had joined them."""
        for session in self.group_relays:
            outbox.relay(session.address, [d for o in outgoing
                                           if o.group in session.interest_groups
                                           for d in o.datagrams])

    def _cull(self) -> None:
        """Remove server-owned bodies that left the world's boundary (``[boundary]`` of the
        world file, or the box derived from its extent), move faster than ``WORLD_LIMIT`` or
        went non-finite (a sim fault must not stop publishing for everyone).

        Removed, not parked: Remove Entity is how DIS says an entity left the exercise, and
        every client, the recorder and the snapshots already handle it; a parked body would
        be a teleport clients see as a jump, in a place no client looks, still costing a
        row and heartbeats every tick. Bodies driven by a session are the client's."""
        w = self.world
        boundary = self.loaded.boundary
        if (boundary.holds(w.position) and np.abs(w.linear_velocity).max(initial=0.0)
                <= WORLD_LIMIT and np.isfinite(w.orientation.sum())):
            return  # the common case: a few reductions per column, no per-row masks
        bad = boundary.outside(w.position)
        bad |= ~(np.abs(w.linear_velocity) <= WORLD_LIMIT).all(axis=1)
        bad |= ~np.isfinite(w.orientation).all(axis=1)
        if not bad.any():
            return
        driven = np.concatenate((self.avatars.body, self.haptics.bodies()))
        lost = w.id[bad & ~np.isin(w.id, driven) & (w.owner < 0)].tolist()
        if not lost:
            return
        self.metrics.reject("body_left_world", len(lost))
        self._remove_announced(lost)

    def _remove_announced(self, bodies: list[int]) -> None:
        """Remove bodies from the world and announce each with a Remove Entity PDU."""
        entities = [self.table.entity_id(b) for b in bodies]
        self.table.remove(bodies)
        for entity in entities:
            self.emit(RemoveEntityPdu(header=self._header(), originating_id=self.server_id,
                                      receiving_id=entity, request_id=self._next_request()))
        self._count_entities()

    def _collisions(self, found: CollisionEvents) -> None:
        limit = self.settings.max_collision_events
        n = len(found)
        if n > limit:
            self.metrics.reject("collision_events_over_limit", n - limit)
        rows = self.world.rows(found.id_a[:limit])
        mass = self.world.mass[rows].tolist()
        # the PDU's location is in the issuing entity's coordinates (its centre as origin)
        relative = found.location[:limit] - self.world.position[rows]
        for a, b, location, velocity, m in zip(found.id_a[:limit].tolist(),
                                               found.id_b[:limit].tolist(),
                                               relative.tolist(),
                                               found.relative_velocity[:limit].tolist(), mass,
                                               strict=True):
            self.emit(CollisionPdu(
                header=self._header(), issuing_entity_id=self.table.entity_id(a),
                colliding_entity_id=self.table.entity_id(b),
                event_id=EventId(self.identity.site, self.identity.application,
                                 self.events.next_sequence & 0xFFFF),
                collision_type=CollisionType.ELASTIC, velocity=Vector3Float(*velocity), mass=m,
                location=Vector3Float(*location)))

    # ------------------------------------------------------------------ snapshots
    def late_join(self, request: bytes) -> list[bytes] | None:
        """The snapshot frames for a live session's request; None for an unknown token.
        With a secret the request must be signed with a fresh counter, so neither the
        Welcome's token alone nor a captured request fetches the world."""
        secret = self.settings.secret.encode() if self.settings.secret else None
        asked = parse_snapshot_request(request, secret)
        session = self.sessions.get(asked.token)
        if session is None:
            return None
        if secret is not None:
            if asked.counter <= session.snapshot_counter:
                raise SnapshotRequestError("snapshot_replay")
            session.snapshot_counter = asked.counter
        self.sessions.promote(session)  # a follow-up to its Welcome, like a datagram
        self.metrics.snapshot_requests.inc()
        return late_join_frames(self.table, self.world_hash,
                                {SESSION_CHANNEL: self.events.last_sequence})

    def take_pending(self) -> Outbox:
        """The queued datagrams, with the events copied by unicast to every client that
        cannot receive multicast (the relay covers the session group too)."""
        outbox, self.pending = self.pending, Outbox(timestamp=self._header().timestamp)
        if outbox.events:
            relayed = [s.address for s in self.sessions if not s.multicast]
            outbox.unicast.extend((address, list(outbox.events)) for address in relayed)
            outbox.kinds["relayed_event"] += len(relayed) * len(outbox.events)
        return outbox

    def stop_freeze(self) -> None:
        """Announce shutdown on the session group (an event: sequenced like the others)."""
        self.emit(StopFreezePdu(header=self._header(), originating_id=self.server_id,
                                receiving_id=EntityId(0xFFFF, 0xFFFF, 0xFFFF),
                                reason=StopFreezeReason.TERMINATION, frozen_behavior=0,
                                request_id=self._next_request()))

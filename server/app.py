"""The authoritative server's world and what happens to it: intents, events, the tick's parts.

Sans-I/O: every method takes ``now`` and returns or queues datagrams in the
:class:`~dve.server.outbound.Mailbox`; the daemon's tick loop owns the sockets and the clock.
The tick itself is :mod:`.pipeline` (one entry point for the daemon, the tests and the
benchmark); the sessions are :class:`~dve.server.session_service.SessionService`.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np

from dve.interest_mgmt.building import Building, building_from_world
from dve.protocol.codec import AnyPdu
from dve.protocol.enums import CollisionType, EntityKind, StopFreezeReason
from dve.protocol.extension import HapticStatePdu, StatusReportPdu, TrackerSensor, TrackerStatePdu
from dve.protocol.header import PduHeader, dis_timestamp
from dve.protocol.pdus import CollisionPdu, CreateEntityPdu, RemoveEntityPdu, StopFreezePdu
from dve.protocol.records import EntityId, EventId, Vector3Float
from dve.protocol.session.sessions import Session, SessionTable
from dve.protocol.session_bodies import HAND_RADIUS
from dve.server.avatars import AvatarTable, heading
from dve.server.config import ServerSettings
from dve.server.entities import EntityTable, Identity, Thresholds
from dve.server.group_keys import GroupKeySchedule
from dve.server.haptic_tools import HapticTools
from dve.server.metrics import ServerMetrics
from dve.server.outbound import Mailbox, Outbox
from dve.server.ownership import Ownership
from dve.server.publishing import Publisher, interest_config
from dve.server.reliability import SESSION_CHANNEL, EventChannel
from dve.server.session_service import SessionService
from dve.server.world_input import WORLD_LIMIT, check_within
from dve.sim import BodyKind, LoadedWorld, StepConfig, load_default_world, load_world, sphere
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
                 metrics: ServerMetrics | None = None, first_sequence: int = 1,
                 physics_backend: str = "numpy") -> None:
        self.settings = settings
        self.loaded = loaded
        self.world = loaded.world
        #: The resolved backend ("numpy" or "opencl"): the daemon resolves the setting
        #: (``auto``'s calibration, the fallback from a device that cannot run) first.
        self.step_config = StepConfig(backend=physics_backend)
        self.world_hash = world_hash
        self.metrics = metrics or ServerMetrics()
        self.identity = Identity(settings.site, settings.application, settings.exercise)
        self.table = EntityTable(self.world, self.identity, Thresholds(
            settings.dr_position_threshold, math.radians(settings.dr_orientation_threshold),
            settings.dr_heartbeat, settings.dr_adaptive))
        self.ownership = Ownership(self.world)
        self.avatars = AvatarTable()
        self.haptics = HapticTools()
        self.events = EventChannel(SESSION_CHANNEL, settings.recovery_window, settings.exercise,
                                   first_sequence)
        building: Building | None = building_from_world(loaded) if loaded.rooms else None
        self.interest = interest_config(settings.cell_size, settings.grid_pool,
                                        settings.room_pool, settings.port)
        #: Interest routes, encoding and bundling of the multicast groups (not the dead
        #: reckoning publisher: that is ``table.publisher``)
        self.routes = Publisher(self.interest, building)
        self.mailbox = Mailbox(self.header().timestamp)
        #: Where the late-join snapshot is served (the daemon sets the bound port).
        self.world_url = f"tcp://{settings.iface}:{settings.snapshot_port}"
        #: ``HOST:PORT`` the multicast leaves from (the daemon sets its sender's address).
        self.event_source = ""
        #: With a secret, the multicast group keys (the tick loop seals with them).
        self.group_keys = (GroupKeySchedule(settings.secret.encode(), settings.group_key_rotation)
                           if settings.secret else None)
        self._request_id = 0
        self.clients = SessionService(self)
        self.count_entities()

    # ------------------------------------------------------------------ identities
    @property
    def server_id(self) -> EntityId:
        return EntityId(self.identity.site, self.identity.application, 0)

    @property
    def sessions(self) -> SessionTable:
        """The session table (:attr:`clients` holds it)."""
        return self.clients.table

    def next_request(self) -> int:
        self._request_id = (self._request_id + 1) & 0xFFFFFFFF
        return self._request_id

    def header(self) -> PduHeader:
        return PduHeader(exercise_id=self.identity.exercise,
                         timestamp=dis_timestamp(self.world.time % 3600.0, absolute=False))

    def emit(self, pdu: AnyPdu) -> None:
        """Sequence an event PDU and queue it for the session group."""
        self.mailbox.event(self.events.emit(pdu), pdu)

    # ------------------------------------------------------------------ session bodies
    def spawn_avatar(self, site: int, name: str) -> int:
        """A new avatar body for the session of ``site``, in that site's spawn slot, announced."""
        slot = (site - 2) % (SPAWN_SLOTS * SPAWN_ROWS)
        row, column = divmod(slot, SPAWN_SLOTS)
        spawn = SPAWN_ORIGIN + SPAWN_SPACING * np.array([column, -row, 0.0])
        body = self.table.add_avatar(spawn, name)
        self.avatars.add(body)
        self.announce_created(body)
        return body

    def remove_bodies_of(self, session: Session) -> None:
        """Remove and announce a session's hands, its haptic tool and its avatar."""
        bodies = list(session.hands.values())
        for body in bodies:
            self.avatars.remove(body)
        tool = self.haptics.drop(session.token)
        if tool is not None:
            bodies.append(tool)
        if session.avatar is not None:
            self.avatars.remove(session.avatar)
            bodies.append(session.avatar)
        self.remove_announced(bodies)

    def announce_created(self, body: int) -> None:
        self.emit(CreateEntityPdu(header=self.header(), originating_id=self.server_id,
                                  receiving_id=self.table.entity_id(body),
                                  request_id=self.next_request()))
        self.count_entities()

    def count_entities(self) -> None:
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
            check_within(sensor.position, "tracker position")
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
                    self.announce_created(driven)
            self.avatars.track(driven, sensor.position, orientation)
        return True

    def haptic_state(self, session: Session, pdu: HapticStatePdu) -> None:
        """The tool pose drives the session's coupled tool body (made on first report)."""
        check_within(pdu.tool_position, "tool position")
        created = self.haptics.drive(self.table, session.token, pdu.entity_id,
                                     pdu.tool_position, pdu.tool_orientation)
        if created is not None:
            self.announce_created(created)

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

    # ------------------------------------------------------------------ the tick's events
    def cull(self) -> None:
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
        self.remove_announced(lost)

    def remove_announced(self, bodies: list[int]) -> None:
        """Remove bodies from the world and announce each with a Remove Entity PDU."""
        entities = [self.table.entity_id(b) for b in bodies]
        self.table.remove(bodies)
        for entity in entities:
            self.emit(RemoveEntityPdu(header=self.header(), originating_id=self.server_id,
                                      receiving_id=entity, request_id=self.next_request()))
        self.count_entities()

    def collisions(self, found: CollisionEvents) -> None:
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
                header=self.header(), issuing_entity_id=self.table.entity_id(a),
                colliding_entity_id=self.table.entity_id(b),
                event_id=EventId(self.identity.site, self.identity.application,
                                 self.events.next_sequence & 0xFFFF),
                collision_type=CollisionType.ELASTIC, velocity=Vector3Float(*velocity), mass=m,
                location=Vector3Float(*location)))

    # ------------------------------------------------------------------ what is queued
    def take_pending(self) -> Outbox:
        """The queued datagrams, with the events copied by unicast to every client that
        cannot receive multicast (the relay covers the session group too)."""
        outbox = self.mailbox.take(self.header().timestamp)
        if outbox.events:
            relayed = [s.address for s in self.sessions if not s.multicast]
            outbox.unicast.extend((address, list(outbox.events)) for address in relayed)
            outbox.kinds["relayed_event"] += len(relayed) * len(outbox.events)
        return outbox

    def stop_freeze(self) -> None:
        """Announce shutdown on the session group (an event: sequenced like the others)."""
        self.emit(StopFreezePdu(header=self.header(), originating_id=self.server_id,
                                receiving_id=EntityId(0xFFFF, 0xFFFF, 0xFFFF),
                                reason=StopFreezeReason.TERMINATION, frozen_behavior=0,
                                request_id=self.next_request()))

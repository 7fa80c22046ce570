"""The server's entity table: the simulation world, the dead-reckoning publisher and the DIS
metadata, row-aligned.

All three are column groups on the world's :class:`~dve.sim.table.RowTable`, so a body added
or removed in the world is added or removed in every group at once; adds go through here to
take an entity number and configure the new rows. Entities are under the server's site and
application: the server simulates every entity, avatars too. DIS entity numbers are 16 bits
(0 is "no entity"): the world file's bodies keep world id + 1 for good (clients map those
numbers to the world file's shapes); bodies made later (avatars, hands, tools) take numbers
above them from an :class:`~dve.protocol.session.id_pool.IdPool`, and a number removed rests
for the DIS entity time-out before it is reused, so churn never runs out of numbers and no
receiver mistakes a new entity for an old one. The rest is measured in simulated time, which
never runs ahead of the wall clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dve.protocol.batch import EntityStateBatch
from dve.protocol.enums import EntityKind
from dve.protocol.header import dis_timestamps
from dve.protocol.records import EntityId
from dve.protocol.session.id_pool import IdPool
from dve.protocol.session_bodies import AVATAR_HALF_LENGTH, AVATAR_RADIUS
from dve.sim import BodyKind, Shape, World, capsule
from dve.sim.dead_reckoning.models import DRState, dr_parameters
from dve.sim.dead_reckoning.publisher import (
    DEFAULT_CANDIDATES,
    DeadReckoningPublisher,
    PublishDecision,
    algorithm_for_body_kind,
)
from dve.sim.orientation import quat_to_euler
from dve.sim.table import Column, ColumnSpec

MAX_ENTITY_NUMBER = 65534
#: The ``head`` column: whether the row is a tracked avatar with a head, the head's pitch and
#: roll relative to the body (rad) and its DIS change indicator.
HEAD = np.dtype([("on", bool), ("angles", np.float32, (2,)), ("change", np.uint8)])
#: A DIS receiver drops an entity unheard for this many heartbeats (IEEE 1278.1's
#: HBT_TIMEOUT_MPLIER): 12 s at the 5 s heartbeat.
DIS_TIMEOUT_HEARTBEATS = 2.4
#: The DIS metadata column group; a new row is a discontinuity (it was just created).
_DIS_COLUMNS: dict[str, ColumnSpec] = {
    "number": (np.int64, (), 0),  # the row's DIS entity number
    "entity_kind": (np.int64, (), EntityKind.PLATFORM),
    "marking": ("S11", (), b""),
    "discontinuous": (bool, (), True),
    "urgent": (bool, (), False),  # publish ahead of the tick's full pass (publish_urgent)
    "head": (HEAD, (), np.zeros((), HEAD)),  # a tracked avatar's head, set by the server
}


class EntityLimitError(RuntimeError):
    """No 16-bit DIS entity number is free now (the caller refuses what asked for one)."""


@dataclass(frozen=True)
class Identity:
    """The server's DIS identity: site, application, exercise."""

    site: int
    application: int
    exercise: int


@dataclass(frozen=True)
class Thresholds:
    """Dead-reckoning publication thresholds for every entity."""

    position: float = 1.0  # m
    orientation: float = math.radians(3.0)  # rad
    heartbeat: float = 5.0  # s
    adaptive: bool = True  # shadow models pick each entity's algorithm (DEFAULT_CANDIDATES)

    @property
    def entity_timeout(self) -> float:
        """When receivers drop a silent entity: the DIS time-out, 2.4 heartbeats."""
        return DIS_TIMEOUT_HEARTBEATS * self.heartbeat


class EntityTable:
    """World rows plus publisher rows plus the DIS metadata the world does not keep."""

    number = Column("_dis")
    entity_kind = Column("_dis")
    marking = Column("_dis")
    discontinuous = Column("_dis")
    urgent = Column("_dis")
    head = Column("_dis")

    def __init__(self, world: World, identity: Identity,
                 thresholds: Thresholds | None = None) -> None:
        self.world = world
        self.identity = identity
        self.thresholds = thresholds or Thresholds()
        kind = world.kind
        adaptive = self.thresholds.adaptive
        self.publisher = DeadReckoningPublisher(
            world.count, algorithm_for_body_kind(kind),
            adaptive=(kind != BodyKind.STATIC) & adaptive,
            candidates=DEFAULT_CANDIDATES if adaptive else (),
            **self._threshold_args(), table=world.table,
        )
        self._dis = world.table.register("dis", _DIS_COLUMNS)
        self.entity_kind = np.where(kind == BodyKind.STATIC, EntityKind.CULTURAL_FEATURE,
                                    EntityKind.PLATFORM)
        names = {v: k for k, v in world.names.items()}
        for body_id, name in names.items():
            self.marking[world.row(body_id)] = name.encode("ascii", "replace")[:11]
        self.discontinuous = False  # the publisher publishes them first anyway (fresh)
        #: Each row's DIS entity number (a column), and the body of each number (-1: none).
        self.number = world.id + 1
        first = int(self.number.max(initial=0)) + 1
        if first > MAX_ENTITY_NUMBER + 1:
            raise EntityLimitError(f"{world.count} bodies exceed the DIS entity numbers")
        self._body_of_number = np.full(MAX_ENTITY_NUMBER + 1, -1, np.int64)
        self._body_of_number[self.number] = world.id
        self.numbers = IdPool(first, MAX_ENTITY_NUMBER, self.thresholds.entity_timeout)

    def _threshold_args(self) -> dict[str, float]:
        t = self.thresholds
        return {"position_threshold": t.position, "orientation_threshold": t.orientation,
                "heartbeat": t.heartbeat}

    @property
    def count(self) -> int:
        return self.world.count

    def entity_id(self, body_id: int) -> EntityId:
        """The DIS id of a live body."""
        return EntityId(self.identity.site, self.identity.application,
                        int(self.number[self.world.row(body_id)]))

    def body_of(self, entity: EntityId) -> int | None:
        """World id of a DIS entity id, None when it is not one of ours or gone."""
        if (entity.site, entity.application) != (self.identity.site, self.identity.application):
            return None
        if not 0 < entity.entity <= MAX_ENTITY_NUMBER:
            return None
        body = int(self._body_of_number[entity.entity])
        return body if body >= 0 and body in self.world else None

    def can_add(self) -> bool:
        """Whether :meth:`add_body` would find an entity number now."""
        return self.numbers.can_take(self.world.time)

    # ------------------------------------------------------------------ rows
    def add_avatar(self, position: np.ndarray, name: str) -> int:
        """A kinematic capsule standing at ``position``; returns its world id."""
        return self.add_body(capsule(AVATAR_RADIUS, AVATAR_HALF_LENGTH), position,
                             BodyKind.KINEMATIC, EntityKind.LIFE_FORM, name)

    def add_body(self, shape: Shape, position: np.ndarray, kind: BodyKind, entity_kind: EntityKind,
                 name: str, mass: float | None = None) -> int:
        """One body in the world and the publisher alike; returns its world id. Raises
        :class:`EntityLimitError` (and adds nothing) when no entity number is free."""
        number = self.numbers.take(self.world.time)
        if number is None:
            raise EntityLimitError("no DIS entity number is free")
        try:
            body = self.world.add_body(shape, position, kind=kind, mass=mass)
        except Exception:
            self.numbers.give_back(number, self.world.time)
            raise
        row = self.world.rows(body)  # every group's fill values so far
        self._body_of_number[number] = body
        self.publisher.configure(row, algorithm_for_body_kind(np.array([kind])),
                                 adaptive=self.thresholds.adaptive, **self._threshold_args())
        self.number[row] = number
        self.entity_kind[row] = entity_kind
        self.marking[row] = name.encode("ascii", "replace")[:11]
        return body

    def remove(self, bodies: list[int]) -> None:
        """Remove bodies from the world, and so from the publisher and the metadata alike."""
        if not bodies:
            return
        numbers = np.unique(self.number[self.world.rows(bodies)])
        self._body_of_number[numbers] = -1
        for number in numbers[numbers >= self.numbers.first].tolist():
            self.numbers.give_back(number, self.world.time)
        self.world.remove(bodies)

    # ------------------------------------------------------------------ state
    def decide(self, wall: float | None = None) -> PublishDecision:
        """Which rows publish now (dead reckoning thresholds, heartbeats, discontinuities);
        ``wall`` keeps heartbeats on the wall clock when simulated time lags."""
        w = self.world
        decision = self.publisher.decide(
            w.time, w.position, w.orientation, w.linear_velocity, w.angular_velocity,
            discontinuous=self.discontinuous, wall=wall,
        )
        self.discontinuous[:] = False
        return decision

    def publish_urgent(self, wall: float | None = None) -> PublishDecision:
        """Publish the urgent rows now, right after physics: a client's avatar whose intent
        the step just applied. Its client measures intent-to-state latency, and the rest
        of the tick (dead reckoning of the whole world, interest management) need not
        stand in between; the tick's :meth:`decide` then finds them up to date."""
        rows = np.flatnonzero(self.urgent)
        self.urgent[:] = False
        self.discontinuous[rows] = False
        w = self.world
        return self.publisher.publish_now(w.time, rows, w.position, w.orientation,
                                          w.linear_velocity, w.angular_velocity, wall)

    def batch(self, rows: np.ndarray, state: DRState) -> EntityStateBatch:
        """Entity State of ``rows`` carrying the given dead-reckoning states."""
        n = len(rows)
        batch = EntityStateBatch.zeros(n)
        batch.entity_id[:, 0] = self.identity.site
        batch.entity_id[:, 1] = self.identity.application
        batch.entity_id[:, 2] = self.number[rows]
        batch.location[:] = state.position
        batch.linear_velocity[:] = state.velocity
        batch.orientation[:] = quat_to_euler(state.orientation)
        batch.dr_algorithm[:] = state.algorithm
        batch.dr_linear_acceleration[:] = state.acceleration
        batch.dr_angular_velocity[:] = state.angular_velocity
        batch.entity_type[:, 0] = self.entity_kind[rows]
        batch.marking[:] = self.marking[rows]
        batch.timestamp[:] = dis_timestamps(state.time)
        batch.exercise_id[:] = self.identity.exercise
        head = self.head[rows]
        batch.has_head[:] = head["on"]
        batch.head[:] = head["angles"]
        batch.head_change[:] = head["change"]
        return batch

    def current_state(self, rows: np.ndarray) -> DRState:
        """The true state of ``rows`` now, in the publisher's algorithms (for snapshots)."""
        w = self.world
        algorithm = self.publisher.algorithm[rows]
        q = w.orientation[rows]
        v, a, w_body = dr_parameters(algorithm, q, w.linear_velocity[rows],
                                     np.zeros((len(rows), 3)), w.angular_velocity[rows])
        return DRState(algorithm, np.full(len(rows), w.time), w.position[rows].copy(), q.copy(),
                       v, a, w_body)

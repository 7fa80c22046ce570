"""One tick as a pipeline of stages that take and return values:

intents → step → collision events → urgent publication → (the answers are sent) →
dead-reckoning decision → interest routes → encode and bundle → (the rest is sent).

:func:`tick_stages` is the pipeline; it yields the two :class:`~dve.server.outbound.Outbox`
parts as soon as each exists, so that the answers to intents (the avatars whose intents the
steps applied, replies, events) leave before the whole world's dead reckoning and interest
management run. :func:`run_tick` drives it with a plain ``send`` (tests, benchmarks); the
daemon's :class:`~dve.server.tick.TickLoop` drives the same generator with its awaited
sends. Either way each stage is timed by one helper into :class:`TickTimings`, which the
tick watch, the metrics and ``bench/bench_server.py`` read.

Catch-up steps (``steps > 1``) advance physics but publish once: rendering work is what an
overloaded server skips, never simulated time. ``wall`` (the loop's clock) keeps heartbeats
on time when simulated time lags.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from dve.interest_mgmt.manager import TickResult
from dve.protocol.extension import ForceFeedbackPdu
from dve.protocol.transport import Address
from dve.server.outbound import Outbox
from dve.server.publishing import Outgoing
from dve.sim import step
from dve.sim.dead_reckoning.models import DRState
from dve.sim.dead_reckoning.publisher import PublishDecision
from dve.sim.physics.events import CollisionEvents

if TYPE_CHECKING:
    from dve.server.app import Server

#: The stages of one tick, in order (``send`` twice: the answers, then the rest).
STAGES = ("intents", "step", "collisions", "urgent", "decide", "routes", "encode", "send")


@dataclass
class TickTimings:
    """Seconds per stage of one tick (``perf_counter``); a stage met twice adds up."""

    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the block as (part of) stage ``name``: the one timing helper."""
        started = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - started


@dataclass(frozen=True)
class Stepped:
    """What the physics steps left: collisions per step, the rows a haptic tool pushed
    (published every step while pushed), and the ForceFeedback per session token."""

    events: tuple[CollisionEvents, ...]
    pushed: np.ndarray
    feedback: tuple[tuple[bytes, ForceFeedbackPdu], ...]


@dataclass(frozen=True)
class Routed:
    """Rows that publish, the group each publishes to, and the interest pass they came
    from (``None`` for the urgent rows, routed by position alone)."""

    decision: PublishDecision
    groups: np.ndarray
    interest: TickResult | None = None


@dataclass(frozen=True)
class Encoded:
    """The multicast datagrams of routed rows, per group."""

    outgoing: tuple[Outgoing, ...]


@dataclass(frozen=True)
class TickOutput:
    """The two parts one tick sent (answers first) and its stage timings."""

    answers: Outbox
    published: Outbox
    timings: TickTimings

    @property
    def events(self) -> list[bytes]:
        return self.answers.events + self.published.events

    @property
    def multicast(self) -> list[tuple[Address, list[bytes], int]]:
        return self.answers.multicast + self.published.multicast

    @property
    def unicast(self) -> list[tuple[Address, list[bytes]]]:
        return self.answers.unicast + self.published.unicast


NO_DECISION = PublishDecision(np.zeros(0, np.int64), np.zeros(0, np.uint8), DRState.empty(0))


def joined_decisions(a: PublishDecision, b: PublishDecision) -> PublishDecision:
    """Two decisions of one tick about different rows, as one."""
    if not len(a.rows):
        return b
    state = DRState(**{name: np.concatenate((column, getattr(b.state, name)))
                       for name, column in a.state.fields().items()})
    return PublishDecision(np.concatenate((a.rows, b.rows)),
                           np.concatenate((a.reasons, b.reasons)), state)


# ---------------------------------------------------------------------- the stages
def apply_intents(server: Server) -> None:
    """The latest HapticState of each tool becomes its body's target (the avatars' intents
    are applied per step, in :func:`step_world`)."""
    server.haptics.apply(server.world)


def step_world(server: Server, steps: int) -> Stepped:
    """``steps`` fixed physics steps, each after the avatars' intents."""
    dt = server.settings.tick_period
    world = server.world
    events, pushed, feedback = [], [], []
    for _ in range(steps):
        server.avatars.apply(world, dt, server.settings.max_avatar_speed)
        result = step(world, dt, server.step_config)
        if len(result.events):
            events.append(result.events)
        rows, replies = server.haptics.contacts(world, result, world.time)
        pushed.append(rows)
        feedback += replies
    return Stepped(tuple(events), np.concatenate(pushed) if pushed else np.zeros(0, np.int64),
                   tuple(feedback))


def collision_events(server: Server, stepped: Stepped) -> Outbox:
    """The steps' consequences as events and replies: pushed rows marked discontinuous,
    ForceFeedback to its session, Collision PDUs, bodies that left the world removed; then
    everything queued since the last tick (the control port's answers included)."""
    server.table.discontinuous[stepped.pushed] = True
    for token, pdu in stepped.feedback:
        session = server.sessions.get(token)
        if session is not None:
            server.mailbox.reply(session.address, pdu)
    for found in stepped.events:
        server.collisions(found)
    server.cull()
    return server.take_pending()


def urgent_routes(server: Server, wall: float | None) -> Routed:
    """The rows whose intents the steps applied, routed by position (no interest pass)."""
    urgent = server.table.publish_urgent(wall)
    return Routed(urgent, server.routes.groups_now(server.table, urgent.rows))


def dead_reckoning(server: Server, wall: float | None) -> PublishDecision:
    """Which rows of the whole world publish now (thresholds, heartbeats)."""
    return server.table.decide(wall)


def interest_routes(server: Server, decision: PublishDecision) -> Routed:
    """The whole world through interest management (relay subscribers: the relayed
    sessions' avatars), and the group each published row goes to."""
    routes = server.routes
    routes.set_subscribers(server.world.rows(server.clients.relay_bodies))
    interest = routes.interest(server.table)
    return Routed(decision, interest.publish_group[decision.rows], interest)


def encode(server: Server, routed: Routed) -> Encoded:
    """Batch-encode the routed rows and bundle each group's slice."""
    return Encoded(tuple(server.routes.multicast(server.table, routed.decision, routed.groups)))


def multicast_part(outbox: Outbox, encoded: Encoded) -> Outbox:
    """``outbox`` with the encoded groups' datagrams added."""
    outbox.multicast.extend((o.address, o.datagrams, o.pdus) for o in encoded.outgoing)
    return outbox


def relays(server: Server, urgent: Routed, routed: Routed, encoded: Encoded) -> Outbox:
    """The unicast copies for clients without multicast: the groups an observer names,
    and for each relayed avatar what its interest perceives (the urgent rows included)."""
    outbox = Outbox()
    clients = server.clients
    for session in clients.group_relays:
        # no position for interest management to filter by: the datagrams of the groups
        # its Interest PDU names, as if it had joined them
        mine = [o for o in encoded.outgoing if o.group in session.interest_groups]
        outbox.relay(session.address, [d for o in mine for d in o.datagrams],
                     sum(o.pdus for o in mine))
    if clients.relay_sessions and routed.interest is not None:
        both = joined_decisions(urgent.decision, routed.decision)
        for session, (datagrams, pdus) in zip(
                clients.relay_sessions,
                server.routes.relay(server.table, both, routed.interest.relevant), strict=True):
            outbox.relay(session.address, datagrams, pdus)
    return outbox


# ---------------------------------------------------------------------- the tick
def tick_stages(server: Server, steps: int, wall: float | None, timings: TickTimings
                ) -> Generator[Outbox, None, None]:
    """The pipeline: yields the answers, then the rest of the world's publication."""
    with timings.stage("intents"):
        apply_intents(server)
    with timings.stage("step"):
        stepped = step_world(server, steps)
    with timings.stage("collisions"):
        answers = collision_events(server, stepped)
    with timings.stage("urgent"):
        urgent = urgent_routes(server, wall)
    with timings.stage("encode"):
        early = encode(server, urgent)
        multicast_part(answers, early)
    yield answers
    with timings.stage("decide"):
        decision = dead_reckoning(server, wall)
    with timings.stage("routes"):
        routed = interest_routes(server, decision)
    with timings.stage("encode"):
        encoded = encode(server, routed)
        published = multicast_part(relays(server, urgent, routed,
                                          Encoded(early.outgoing + encoded.outgoing)), encoded)
    server.metrics.groups.set(len({o.group for o in early.outgoing + encoded.outgoing}))
    yield published


def run_tick(server: Server, steps: int = 1, wall: float | None = None,
             send: Callable[[Outbox], None] | None = None) -> TickOutput:
    """One tick: the pipeline, each part handed to ``send`` as it comes (timed as the
    ``send`` stage); the parts and the timings."""
    timings = TickTimings()
    parts = []
    for part in tick_stages(server, steps, wall, timings):
        if send is not None:
            with timings.stage("send"):
                send(part)
        parts.append(part)
    answers, published = parts
    return TickOutput(answers, published, timings)

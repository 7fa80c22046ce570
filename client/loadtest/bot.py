"""One load-test client: a real :class:`Client` (Join, late join, heartbeats, Nacks, real
multicast memberships) made light enough that one process runs hundreds of them.

What is lighter than ``dve client``: cell-group datagrams that hold only Entity State are
not decoded into a world view; they are counted and searched (one numpy view) for the own
avatar, whose state answers the bot's intents (:mod:`.loadtest_latency`) and tells it
where it is. Only the *probe* bot of a worker keeps the full remote view, and compares it
now and then with the server's truth (a late-join snapshot) for the dead-reckoning error.
Upkeep (heartbeat, Nack polls, memberships) runs once a second instead of 50 times.
Loss is what the bot can see: datagrams its sockets dropped (kernel counters in
``/proc/net/udp`` plus the receive queue's own drops) and gaps in the session group's
event sequence numbers before recovery.
"""

from __future__ import annotations

import asyncio
import math
import os
import random
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.console.bots import Behaviour, Patrol, Wander
from dve.client.errors import ClientError
from dve.client.late_join import fetch_snapshot
from dve.client.loadtest.latency import IntentMatcher, world_velocity
from dve.client.loadtest.sampling import IntentPacer
from dve.client.remote import Frame, entity_keys
from dve.client.session import NotJoined
from dve.client.stats import extrapolation_error
from dve.client.world import LocalWorld
from dve.protocol.batch import ESPDU_DTYPE, ESPDU_SIZE, decode_entity_states
from dve.protocol.bundle import unbundle
from dve.protocol.codec import AnyPdu, decode
from dve.protocol.enums import EntityKind
from dve.protocol.errors import ProtocolError
from dve.protocol.event_datagram import tagged_events
from dve.protocol.extension import (
    EventSequencePdu,
    ForceFeedbackPdu,
    HapticStatePdu,
    TrackerSensor,
    TrackerStatePdu,
)
from dve.protocol.header import PduType

BEHAVIOURS = ("wander", "crowd", "patrol")
#: Where the crowd gathers (next to the server's spawn row) and how far it spreads.
CROWD_CENTRE = np.array([12.0, -6.0, 0.0])
CROWD_SPREAD_M = 6.0
PATROL_SIDE_M = 40.0
#: Re-send an unchanged wish this often (a lost AvatarControl heals).
INTENT_REFRESH_S = 1.0
INTENT_TIMEOUT_S = 5.0
#: Entities the probe compares: updated within a DR heartbeat (5 s) and some slack.
FRESH_S = 6.0
UPKEEP_S = 1.0
#: Memberships are recomputed when the avatar has walked this far since the last time (a
#: fifth of the default 25 m cell, inside the half-cell hysteresis margin): a
#: thousand bots recomputing them every second cost the load generator most of a core.
MEMBERSHIP_STEP_M = 5.0
_STATE_TYPE = bytes([int(PduType.ENTITY_STATE)])
_TYPE_AT = ESPDU_DTYPE.fields["pdu_type"][1]
_LENGTH_AT = ESPDU_DTYPE.fields["length"][1]
_LENGTH_HIGH, _LENGTH_LOW = bytes([ESPDU_SIZE >> 8]), bytes([ESPDU_SIZE & 0xFF])
_ENTITY_ID_AT = ESPDU_DTYPE.fields["entity_id"][1]
_EMPTY_FRAME = Frame(0.0, np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4)),
                     np.zeros(0, "S11"), np.zeros(0, np.int64), np.zeros(0))


class BehaviourSpecError(ClientError):
    """A load-test behaviour name that is not one of :data:`BEHAVIOURS`."""


def make_behaviour(name: str, rng: random.Random, start: np.ndarray | None = None) -> Behaviour:
    """The steering of one bot: ``wander`` (near home), ``crowd`` (everyone mills about one
    spot: the densest interest), ``patrol`` (a square from where it starts)."""
    if name == "wander":
        return Wander(rng=rng)
    if name == "crowd":
        points = CROWD_CENTRE + np.column_stack((
            [rng.uniform(-CROWD_SPREAD_M, CROWD_SPREAD_M) for _ in range(4)],
            [rng.uniform(-CROWD_SPREAD_M, CROWD_SPREAD_M) for _ in range(4)], np.zeros(4)))
        return Patrol(points)
    if name == "patrol":
        origin = np.zeros(3) if start is None else np.asarray(start, float)
        angle = rng.uniform(0.0, 2 * math.pi)
        c, s = math.cos(angle) * PATROL_SIDE_M, math.sin(angle) * PATROL_SIDE_M
        corners = np.array([[0, 0, 0], [c, s, 0], [c - s, s + c, 0], [-s, c, 0]], float)
        return Patrol(origin + corners)
    raise BehaviourSpecError(f"unknown behaviour {name!r}: use one of {', '.join(BEHAVIOURS)}")


@dataclass(frozen=True)
class BotRole:
    """What one bot does besides walking."""

    behaviour: str = "wander"
    tracker: bool = False  # also sends TrackerState for both hands every frame
    haptic: bool = False  # also sends HapticState (a tool beside the avatar) every frame
    probe: bool = False  # keeps the full world view and samples the DR error
    seed: int = 0
    intent_hz: float = 0.0  # measured intents a second beyond the behaviour's own turns


def is_state_bundle(data: bytes, count: int) -> bool:
    """``count`` back-to-back 144-byte Entity State PDUs (type byte 1, length 144)? Strided
    byte slices compare in C: this runs for every datagram every bot receives."""
    return (data[_TYPE_AT::ESPDU_SIZE] == _STATE_TYPE * count
            and data[_LENGTH_AT::ESPDU_SIZE] == _LENGTH_HIGH * count
            and data[_LENGTH_AT + 1::ESPDU_SIZE] == _LENGTH_LOW * count)


def own_state_offset(data: bytes, entity_id: bytes) -> int:
    """Start of the last PDU in a state bundle whose Entity ID is ``entity_id`` (the 6
    big-endian bytes), -1 if none: a byte search, decoding nothing else."""
    end = len(data)
    while (at := data.rfind(entity_id, 0, end)) >= 0:
        if at % ESPDU_SIZE == _ENTITY_ID_AT:
            return at - _ENTITY_ID_AT
        end = at + len(entity_id) - 1  # an earlier match may overlap this one
    return -1


def socket_inode(endpoint: object) -> int | None:
    """The inode of an endpoint's socket (the key of its row in /proc/net/udp)."""
    transport = getattr(endpoint, "_transport", None)
    sock = transport.get_extra_info("socket") if transport is not None else None
    if sock is None or sock.fileno() < 0:
        return None
    return os.fstat(sock.fileno()).st_ino


class LoadBot(Client):
    """An avatar client driven by a behaviour, measuring what the load test reports."""

    def __init__(self, config: ClientConfig, role: BotRole, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        light = replace(config, wants_avatar=True, maintenance_interval=UPKEEP_S,
                        kernel_stamps=True)
        super().__init__(light, clock=clock, rng=random.Random(role.seed))
        self.role = role
        self.rng = random.Random(role.seed)
        self.behaviour: Behaviour | None = None
        self.pacer = IntentPacer(0.0, self.rng, 0.0)
        self.frames = 0  # stepped since joined: did the load generator keep its frame rate?
        self.intents = IntentMatcher()
        self.own_id: tuple[int, int, int] | None = None
        self.own: tuple[float, np.ndarray, np.ndarray] | None = None  # time, position, vel
        self.bytes_sent = 0
        self.datagrams_received = 0
        self.force_feedback = 0
        self.event_sequences: set[int] = set()
        self.join_s: float | None = None
        self.started_at: float | None = None
        self.dr_errors: list[dict[str, float]] = []
        self._inodes: tuple[frozenset[tuple[str, int]], list[int]] = (frozenset(), [])
        self._socket_drops: dict[int, int] = {}  # inode -> kernel drops last read
        self._membership_at: np.ndarray | None = None
        self._last_intent = -math.inf
        self.listeners.append(self._count_feedback)

    # ---------------------------------------------------------------- joining
    async def start_timed(self, known_world: tuple[str, LocalWorld] | None = None) -> None:
        """Join (Welcome, snapshot, memberships) and start walking; times the whole join.

        ``known_world`` (hash, world) spares a process of many bots matching the same
        world file once per bot."""
        if known_world is not None:
            self._world_hash, self.world = known_world
        started = self.clock()
        await self.start()
        self.started_at = self.clock()
        self.join_s = self.started_at - started
        welcome = self._require_avatar()
        self.own_id = tuple(welcome.avatar)
        here = self.focus.copy()
        self.own = (self.clock(), here, np.zeros(3))
        self.behaviour = make_behaviour(self.role.behaviour, self.rng, here)
        self.pacer = IntentPacer(self.role.intent_hz, self.rng, self.clock())
        if not self.role.probe:
            self.remote.reset()  # the snapshot's 10,000 rows are not kept by every bot

    # ---------------------------------------------------------------- receiving
    def _on_datagram(self, data: bytes, unicast: bool, arrived: float | None = None) -> None:
        self.datagrams_received += 1
        count, rest = divmod(len(data), ESPDU_SIZE)
        if not unicast and self.session.joined and count and not rest and is_state_bundle(
                data, count):
            self._on_states(data, count, arrived)
            return
        if not unicast:
            self._note_sequence(data)
        super()._on_datagram(data, unicast, arrived)

    def _on_states(self, data: bytes, count: int, arrived: float | None = None) -> None:
        now = self.clock()
        self.stats.count_received(now, count, len(data))
        if self.role.probe:
            self.remote.apply_states(now, decode_entity_states(data))
        if self.own_id is None:
            return
        offset = own_state_offset(data, struct.pack(">3H", *self.own_id))
        if offset < 0:
            return
        row = np.frombuffer(data, ESPDU_DTYPE, count=1, offset=offset)
        velocity = world_velocity(row["linear_velocity"], row["orientation"],
                                  row["dr_algorithm"])[0]
        position = row["location"][0].astype(np.float64)
        self.own = (now, position, velocity)
        self.focus = position
        # how long it sat in this process's queue (the monotonic clock the stamps use)
        backlog = 0.0 if arrived is None else max(0.0, time.monotonic() - arrived)
        self.intents.observed(now, velocity, backlog)

    def _note_sequence(self, data: bytes) -> None:
        """Sequence numbers heard on multicast (before any recovery), for the loss figure."""
        try:
            parts = unbundle(data)
            pdus = [decode(parts[tag]) for tag in tagged_events(parts).values()]
        except ProtocolError:
            return  # the base class counts the bad datagram
        self.event_sequences.update(pdu.sequence for pdu in pdus
                                    if isinstance(pdu, EventSequencePdu) and pdu.channel == 0)

    def _count_feedback(self, pdu: AnyPdu) -> None:
        if isinstance(pdu, ForceFeedbackPdu):
            self.force_feedback += 1

    async def _send_raw(self, datagram: bytes) -> None:
        await super()._send_raw(datagram)
        self.bytes_sent += len(datagram)

    async def _follow_focus(self, force: bool = False) -> None:
        moved = (np.inf if self._membership_at is None
                 else float(np.hypot(*(self.focus - self._membership_at)[:2])))
        if force or moved >= MEMBERSHIP_STEP_M:
            self._membership_at = np.array(self.focus, np.float64)
            await super()._follow_focus(force)

    # ---------------------------------------------------------------- walking
    def position(self, now: float) -> np.ndarray:
        """Where the avatar is now, dead-reckoned from its last Entity State."""
        assert self.own is not None
        at, position, velocity = self.own
        return position + velocity * (now - at)

    async def step_frame(self, now: float) -> None:
        """One frame: steer, send the wish if it changed (or is due a refresh), hands, tool."""
        if not self.session.joined or self.behaviour is None or self.failure is not None:
            return
        self.frames += 1
        me = self.position(now)
        velocity, yaw_rate = self.behaviour.steer(now, me, _EMPTY_FRAME)
        velocity = self.pacer.pace(now, np.asarray(velocity, np.float64))
        # the clock starts at this bot's send, not at the frame's start: a frame of
        # hundreds of bots (the loop serving their sockets meanwhile) takes tens of ms
        new = self.intents.sent(self.clock(), velocity)
        if new or now - self._last_intent >= INTENT_REFRESH_S:
            self._last_intent = now
            await self.control_avatar(velocity, yaw_rate)
        avatar = self._require_avatar().avatar
        if self.role.tracker:
            sway = 0.1 * math.sin(now)
            hands = tuple(
                TrackerSensor(sensor, tuple((me + np.array([side * 0.3, sway, 0.4])).tolist()),
                              (0.0, 0.0, 0.0, 1.0), now)
                for sensor, side in ((1, -1.0), (2, 1.0)))
            await self.send([TrackerStatePdu(entity_id=avatar, sensors=hands)])
        if self.role.haptic:
            await self.send([HapticStatePdu(
                entity_id=avatar, tool_position=tuple(
                    (me + np.array([0.6, 0.0, 0.1 * math.sin(now)])).tolist()),
                tool_orientation=(0.0, 0.0, 0.0, 1.0), tool_velocity=(0.0, 0.0, 0.0),
                commanded_force=(0.0, 0.0, 0.0), timestamp=now)])
        self.intents.expire(now, INTENT_TIMEOUT_S)

    # ---------------------------------------------------------------- measuring
    async def sample_dr_error(self) -> dict[str, float] | None:
        """Probe only: the shown positions of fresh entities against a snapshot (truth)."""
        welcome = self.session.welcome
        if not self.role.probe or welcome is None:
            return None
        asked = self.clock()
        snapshot = await fetch_snapshot(welcome.world_url, self.session.snapshot_request(),
                                        self.config.snapshot_timeout)
        when = (asked + self.clock()) / 2  # the server cut it between asking and arrival
        frame = self.remote.frame(when)
        truth_keys = entity_keys(snapshot.states.entity_id)
        fresh = frame.age <= FRESH_S
        common, shown_rows, truth_rows = np.intersect1d(frame.keys[fresh], truth_keys,
                                                        return_indices=True)
        if not len(common):
            return None
        shown = frame.position[fresh][shown_rows]
        truth = snapshot.states.location[truth_rows]
        sample = {f"all_{k}": v for k, v in extrapolation_error(shown, truth).items()}
        avatars = snapshot.states.entity_type[truth_rows, 0] == EntityKind.LIFE_FORM
        sample.update({f"avatar_{k}": v for k, v in
                       extrapolation_error(shown[avatars], truth[avatars]).items()})
        sample["entities"] = float(len(common))
        self.dr_errors.append(sample)
        return sample

    def inodes(self) -> list[int]:
        """Socket inodes (control socket and multicast receivers), cached while the
        memberships stay the same (each group has its own socket)."""
        joined, inodes = self._inodes
        if not inodes or joined != self._groups.joined:
            joined = self._groups.joined
            endpoints = [self._control, *self._groups.receivers]
            inodes = [i for i in map(socket_inode, endpoints) if i is not None]
            self._inodes = (joined, inodes)
        return inodes

    def kernel_drops(self, drops: dict[int, int]) -> int:
        """Kernel receive drops of every socket this bot has had, from a read of
        /proc/net/udp (``drops`` by inode): a group's socket closes when the bot leaves
        the group, and what it dropped still counts."""
        for inode in self.inodes():
            if inode in drops:
                self._socket_drops[inode] = drops[inode]
        return sum(self._socket_drops.values())

    def event_gaps(self) -> tuple[int, int]:
        """(events missed on multicast, events expected) between the first and last heard."""
        if not self.event_sequences:
            return 0, 0
        expected = max(self.event_sequences) - min(self.event_sequences) + 1
        return expected - len(self.event_sequences), expected

    def queue_drops(self) -> int:
        endpoints = [self._control, *self._groups.receivers]
        return self._groups.retired_drops + sum(e.dropped for e in endpoints if e is not None)


#: Each worker's bots take their frames in this many evenly spaced slices of the frame
#: period: real clients' frames fall at random phases of the server's tick; one burst of
#: every bot at once would give every intent the same wait for the tick.
FRAME_SLICES = 8


async def run_frames(bots: list[LoadBot], frame_hz: float, until: float,
                     clock: Callable[[], float] = time.monotonic) -> None:
    """Drive every joined bot's frame at ``frame_hz`` until ``until``, in
    :data:`FRAME_SLICES` staggered slices (one task for all: a thousand sleeping tasks
    cost more than one loop over a list)."""
    period = 1.0 / (frame_hz * FRAME_SLICES)
    next_at = clock()
    part = 0
    while (now := clock()) < until:
        for bot in bots[part::FRAME_SLICES]:
            try:
                await bot.step_frame(now)
            except NotJoined:
                pass  # a Stop/Freeze ended its session mid-frame: it is rejoining
            except (ClientError, OSError) as exc:
                bot.failure = bot.failure or exc
        part = (part + 1) % FRAME_SLICES
        next_at += period
        await asyncio.sleep(max(0.0, next_at - clock()))

"""From the client's view of the world to what every page gets, built once per tick.

Each tick the feed takes the client's smoothed frame and packs it with the collision
flashes, tool contacts, the viewer's interest cells and aura/focus, its stats and (in
replay) the player's position into one binary frame. The static world and the roster are
JSON, re-sent only when their version changes; an item carries all three, so a page's
sender can send whatever that page has not seen yet, in order.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dve.client.client import Client
from dve.client.viewer.events import (
    CollisionFlashes,
    ToolContacts,
    collision_point,
    impact_momentum,
)
from dve.client.viewer.frames import encode_frame
from dve.client.viewer.interest import ViewMembership
from dve.client.viewer.kinds import KindedEntities
from dve.client.viewer.scene import Roster, WorldScene
from dve.protocol.codec import AnyPdu
from dve.protocol.pdus import CollisionPdu
from dve.protocol.session_bodies import AURA, TOOL_RADIUS

#: Columns of the "stat" block, in order (the page reads them by position).
STAT_COLUMNS = ("entities", "pdus_per_s", "update_age_mean", "update_age_max",
                "bytes_per_s", "groups", "rtt")
DEFAULT_CELL_SIZE = 25.0


@dataclass(frozen=True)
class Versioned:
    """A JSON message and the version it belongs to."""

    version: int
    text: str


@dataclass(frozen=True)
class FeedItem:
    """What one tick offers every page."""

    world: Versioned
    roster: Versioned
    frame: bytes


#: Replay position, duration, paused (0/1) and speed, or None when live.
PlayState = Callable[[], tuple[float, float, bool, float] | None]


class ViewerFeed:
    """Builds :class:`FeedItem` s from a :class:`Client` (before it starts: the feed gives it
    a remote-entity table that keeps kinds); register :meth:`on_pdu` as its listener."""

    def __init__(self, client: Client, play_state: PlayState | None = None) -> None:
        self.client = client
        # the viewer draws by entity kind too, which the client's own table does not keep
        client.remote = self.entities = KindedEntities(client.config.blend_time,
                                                       client.config.entity_timeout)
        self.play_state = play_state
        self.flashes = CollisionFlashes()
        self.contacts = ToolContacts(TOOL_RADIUS)
        self.roster = Roster()
        self.sequence = 0
        self._scene_of: object = None
        self._scene = WorldScene(None, DEFAULT_CELL_SIZE)
        self._world = Versioned(0, "")
        self._roster = Versioned(0, "")
        self._roster_stale = True

    # ---------------------------------------------------------------- events
    def on_pdu(self, pdu: AnyPdu) -> None:
        """Client listener: collisions become flashes."""
        if not isinstance(pdu, CollisionPdu):
            return
        now = self.client.clock()
        point = collision_point(pdu, self.client.frame(now))
        if point is not None:
            self.flashes.add(now, point, impact_momentum(pdu))

    # ---------------------------------------------------------------- frames
    def scene(self) -> WorldScene:
        """The scene of the world the client matched (a rejoin may bring another)."""
        client = self.client
        if client.world is not self._scene_of and client.welcome is not None:
            self._scene_of = client.world
            self._scene = WorldScene(client.world, client.welcome.group_plan.cell_size)
            self._world = Versioned(self._world.version + 1,
                                    json.dumps(self._scene.description()))
            self.roster = Roster()  # every entity's shape may differ in another world
            self._roster_stale = True
        return self._scene

    def build(self, now: float) -> FeedItem:
        scene = self.scene()
        frame = self.client.frame(now)
        changed = self.roster.update(scene, frame.keys, frame.marking, frame.owner,
                                     self.entities.kinds_of(frame.keys))
        if changed or self._roster_stale:
            self._roster_stale = False
            # versions rise across worlds too: a page must never keep a stale roster
            version = self._roster.version + 1
            self._roster = Versioned(version, json.dumps(self.roster.message(version)))
        self.sequence += 1
        blocks = {
            "pos ": frame.position,
            "rot ": frame.orientation,
            "head": frame.head if frame.head is not None else np.zeros((len(frame), 2)),
            "age ": frame.age,
            "hits": self.flashes.block(now),
            "tool": self.contacts.block(frame, self.roster, scene),
            "focs": self._focus_block(),
            "cell": self._cells_block(),
            "stat": self._stats_block(),
        }
        play = self.play_state() if self.play_state is not None else None
        if play is not None:
            position, duration, paused, speed = play
            blocks["play"] = np.array([[position, duration, float(paused), speed]])
        data = encode_frame(self.sequence, now, self._roster.version, blocks)
        return FeedItem(self._world, self._roster, data)

    def _focus_block(self) -> np.ndarray:
        """Where the viewer looks, its aura (the server's visual aura) and receive radius."""
        focus = self.client.focus
        return np.array([[*focus, AURA[0], self.client.config.view_radius]])

    def _cells_block(self) -> np.ndarray:
        """``(k, 2)`` grid cells (x, y indices) around the focus that the viewer receives."""
        membership = self.client.membership
        if not isinstance(membership, ViewMembership):
            return np.zeros((0, 2))
        return membership.cells(self.client.focus)[:, :2]

    def _stats_block(self) -> np.ndarray:
        summary = self.client.summary()
        return np.array([[summary[name] for name in STAT_COLUMNS]])

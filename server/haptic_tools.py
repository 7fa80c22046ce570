"""Haptic tools on the server: each HapticState drives a small dynamic body through a virtual
coupling (dve.sim.physics.coupling), so the tool pushes objects with bounded force and is stopped by
them; while that body touches something the client gets ForceFeedback.

The force reported is the coupling spring's pull, ``k m (target - position)`` clamped to the
coupling's maximum: what the device must render so the user feels the object that holds the
proxy back. Contacts are matched to tools with array operations; the only loop is over the
tools that touch something this tick (to build their PDUs).

A HapticState only records the tool's target pose (a client sends 100 a second, the tick
runs at 60 Hz, and only the latest pose before a step matters): :meth:`HapticTools.apply`
writes every pending target into the coupling table in one array operation per tick, and
:meth:`HapticTools.contacts` matches the step's contacts to tools once for both the pushed
bodies and the ForceFeedback replies.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dve.protocol.enums import EntityKind
from dve.protocol.extension import ForceFeedbackPdu
from dve.protocol.records import EntityId
from dve.protocol.session_bodies import TOOL_RADIUS
from dve.server.entities import EntityTable
from dve.sim import BodyKind, StepResult, World, sphere
from dve.sim.physics.coupling import Coupling, couple
from dve.sim.physics.coupling import table as coupling_table

TOOL_MASS = 0.5
STIFFNESS = 400.0  # 1/s^2 per unit mass
DAMPING = 40.0
MAX_FORCE = 40.0  # N
PUSH_LINGER = 0.5  # s a pushed body stays published every step after the last push


Pose = tuple[float, float, float, float, float, float, float]  # position, quaternion
#: Sessions, tool rows, and per contact: tool index on side a, on side b, a tool pushes
_Touching = tuple[list[bytes], np.ndarray, np.ndarray, np.ndarray, np.ndarray]


@dataclass
class _Tool:
    body: int
    entity: EntityId  # the client's HapticState entity id, echoed in ForceFeedback


class HapticTools:
    """The coupled tool bodies of all sessions (by session token)."""

    def __init__(self) -> None:
        self.tools: dict[bytes, _Tool] = {}
        self.last_pushed: dict[int, float] = {}  # world id -> simulated time of last push
        self.pending: dict[bytes, Pose] = {}  # latest target per session, not yet applied

    def bodies(self) -> np.ndarray:
        return np.array([t.body for t in self.tools.values()], np.int64)

    def drive(self, table: EntityTable, token: bytes, entity: EntityId,
              position: tuple[float, float, float],
              orientation: tuple[float, float, float, float]) -> int | None:
        """Set a session's tool target for the next step (creating and coupling its body
        first); returns a new body id."""
        tool = self.tools.get(token)
        created = None
        if tool is None:
            created = table.add_body(sphere(TOOL_RADIUS), position, BodyKind.DYNAMIC,
                                     EntityKind.PLATFORM, "tool", mass=TOOL_MASS)
            tool = self.tools[token] = _Tool(created, entity)
            couple(table.world, Coupling(created, np.asarray(position, float),
                                         np.array([0.0, 0.0, 0.0, 1.0]), STIFFNESS, DAMPING,
                                         MAX_FORCE))
        self.pending[token] = (*position, *orientation)  # type: ignore[assignment]
        return created

    def apply(self, world: World) -> None:
        """Write the pending targets into the coupling table (before a step), all at once;
        a zero quaternion means no rotation."""
        if not self.pending:
            return
        coupled = coupling_table(world)
        index = {int(b): i for i, b in enumerate(coupled.body.tolist())}
        found = [(index[self.tools[t].body], pose) for t, pose in self.pending.items()
                 if t in self.tools and self.tools[t].body in index]
        self.pending.clear()
        if not found:
            return
        rows = np.array([row for row, _ in found], np.int64)
        pose = np.array([p for _, p in found], float)
        q = pose[:, 3:]
        norm = np.linalg.norm(q, axis=1, keepdims=True)
        coupled.target_position[rows] = pose[:, :3]
        coupled.target_orientation[rows] = np.where(norm > 1e-9, q / np.maximum(norm, 1e-9),
                                                    [0.0, 0.0, 0.0, 1.0])

    def drop(self, token: bytes) -> int | None:
        """Forget a session's tool; returns its body id for removal."""
        self.pending.pop(token, None)
        tool = self.tools.pop(token, None)
        return None if tool is None else tool.body

    def contacts(self, world: World, result: StepResult, now: float
                 ) -> tuple[np.ndarray, list[tuple[bytes, ForceFeedbackPdu]]]:
        """The rows of the bodies to publish every step for the tools' pushes
        (:meth:`_pushed`) and the ForceFeedback replies of this step (:meth:`_feedback`),
        from one matching of the step's contacts to the tools."""
        touching = self._tool_contacts(world, result) if self.tools and len(result.contacts) \
            else None
        return (self._pushed(world, result, now, touching),
                self._feedback(world, result, now, touching))

    def _tool_contacts(self, world: World, result: StepResult) -> _Touching:
        """Sessions, tool rows, and per contact row of this step: the tool index on side a
        and on side b (-1: not a tool), and whether a tool pushes in it."""
        tokens = list(self.tools)
        bodies = np.array([self.tools[t].body for t in tokens], np.int64)
        rows = world.rows(bodies)
        contacts = result.contacts
        tool_of_row = np.full(world.count, -1, np.int64)
        tool_of_row[rows] = np.arange(len(rows))
        ta, tb = tool_of_row[contacts.a], tool_of_row[contacts.b]
        hit = (result.normal_impulse > 0.0) & ((ta >= 0) | (tb >= 0))
        return tokens, rows, ta, tb, hit

    def _pushed(self, world: World, result: StepResult, now: float,
                touching: _Touching | None) -> np.ndarray:
        """Rows of the dynamic bodies a tool pushed in the last ``PUSH_LINGER`` seconds.

        The hand moves them by centimetres, far below the dead-reckoning threshold (1 m), so
        the server publishes them every step while they are pushed (everyone sees the object
        move with the tool, not a jump at the next heartbeat) and a little after: friction
        stops a released box within a few steps, and without those last updates receivers
        would extrapolate its last push velocity for up to a metre. ``touching`` is
        :meth:`_tool_contacts` of this step (None: no tool touched anything).
        """
        if touching is not None:
            _, _, ta, _, hit = touching
            other = np.where(ta >= 0, result.contacts.b, result.contacts.a)[hit]
            other = other[world.kind[other] == BodyKind.DYNAMIC]
            self.last_pushed.update(dict.fromkeys(world.id[other].tolist(), now))
        if not self.last_pushed:
            return np.zeros(0, np.int64)
        ids = np.fromiter(self.last_pushed, np.int64)
        keep = ids[world.alive(ids) & (now - np.fromiter(self.last_pushed.values(), float)
                                       <= PUSH_LINGER)]
        self.last_pushed = {b: self.last_pushed[b] for b in keep.tolist()}
        return world.rows(keep)

    def _feedback(self, world: World, result: StepResult, now: float,
                  touching: _Touching | None) -> list[tuple[bytes, ForceFeedbackPdu]]:
        """ForceFeedback for every tool whose body touched something in this step."""
        if touching is None or not touching[4].any():
            return []
        tokens, rows, ta, tb, hit = touching
        contacts = result.contacts
        which = np.where(ta >= 0, ta, tb)[hit]
        normal = contacts.normal[hit] * np.where(ta[hit] >= 0, 1.0, -1.0)[:, None]
        point = contacts.point[hit]
        coupled = coupling_table(world)
        index = {int(b): i for i, b in enumerate(coupled.body.tolist())}
        out = []
        for t in np.unique(which).tolist():
            mine = which == t
            row = rows[t]
            token = tokens[t]
            target = coupled.target_position[index[self.tools[token].body]]
            force = STIFFNESS * TOOL_MASS * (target - world.position[row])
            size = np.linalg.norm(force)
            if size > MAX_FORCE:
                force *= MAX_FORCE / size
            n = normal[mine].sum(axis=0)
            n /= max(np.linalg.norm(n), 1e-12)
            out.append((token, ForceFeedbackPdu(
                entity_id=self.tools[token].entity, force=tuple(force.tolist()),
                contact_point=tuple(point[mine].mean(axis=0).tolist()),
                contact_normal=tuple(n.tolist()), stiffness=STIFFNESS * TOOL_MASS,
                damping=DAMPING * TOOL_MASS, timestamp=now)))
        return out

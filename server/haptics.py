"""Haptic tools on the server: each HapticState drives a small dynamic body through a virtual
coupling (dve.sim.coupling), so the tool pushes objects with bounded force and is stopped by
them; while that body touches something the client gets ForceFeedback.

The force reported is the coupling spring's pull, ``k m (target - position)`` clamped to the
coupling's maximum: what the device must render so the user feels the object that holds the
proxy back. Contacts are matched to tools with array operations; the only loop is over the
tools that touch something this tick (to build their PDUs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dve.protocol.extension import ForceFeedbackPdu
from dve.protocol.records import EntityId
from dve.sim import BodyKind, StepResult, World, sphere
from dve.sim.coupling import Coupling, couple
from dve.sim.coupling import table as coupling_table

from .entities import KIND_PLATFORM, EntityTable

TOOL_RADIUS = 0.05
TOOL_MASS = 0.5
STIFFNESS = 400.0  # 1/s^2 per unit mass
DAMPING = 40.0
MAX_FORCE = 40.0  # N


@dataclass
class _Tool:
    body: int
    entity: EntityId  # the client's HapticState entity id, echoed in ForceFeedback


class HapticTools:
    """The coupled tool bodies of all sessions (by session token)."""

    def __init__(self) -> None:
        self.tools: dict[bytes, _Tool] = {}

    def bodies(self) -> np.ndarray:
        return np.array([t.body for t in self.tools.values()], np.int64)

    def drive(self, table: EntityTable, token: bytes, entity: EntityId,
              position: tuple[float, float, float],
              orientation: tuple[float, float, float, float]) -> int | None:
        """Move a session's tool target (creating its body first); returns a new body id."""
        world = table.world
        tool = self.tools.get(token)
        created = None
        if tool is None:
            created = table.add_body(sphere(TOOL_RADIUS), position, BodyKind.DYNAMIC,
                                     KIND_PLATFORM, "tool", mass=TOOL_MASS)
            tool = self.tools[token] = _Tool(created, entity)
        q = np.asarray(orientation, float)
        norm = np.linalg.norm(q)
        couple(world, Coupling(tool.body, np.asarray(position, float),
                               q / norm if norm > 1e-9 else np.array([0.0, 0.0, 0.0, 1.0]),
                               STIFFNESS, DAMPING, MAX_FORCE))
        return created

    def drop(self, token: bytes) -> int | None:
        """Forget a session's tool; returns its body id for removal."""
        tool = self.tools.pop(token, None)
        return None if tool is None else tool.body

    def feedback(self, world: World, result: StepResult, now: float
                 ) -> list[tuple[bytes, ForceFeedbackPdu]]:
        """ForceFeedback for every tool whose body touched something in this step."""
        if not self.tools:
            return []
        tokens = list(self.tools)
        bodies = np.array([self.tools[t].body for t in tokens], np.int64)
        rows = world.rows(bodies)
        contacts = result.contacts
        pushing = result.normal_impulse > 0.0
        tool_of_row = np.full(world.count, -1, np.int64)
        tool_of_row[rows] = np.arange(len(rows))
        ta = tool_of_row[contacts.a] if len(contacts) else np.zeros(0, np.int64)
        tb = tool_of_row[contacts.b] if len(contacts) else np.zeros(0, np.int64)
        hit = pushing & ((ta >= 0) | (tb >= 0))
        if not hit.any():
            return []
        which = np.where(ta >= 0, ta, tb)[hit]
        normal = contacts.normal[hit] * np.where(ta[hit] >= 0, 1.0, -1.0)[:, None]
        point = contacts.point[hit]
        coupled = coupling_table(world)
        index = {int(b): i for i, b in enumerate(coupled.body.tolist())}
        out = []
        for t in np.unique(which).tolist():
            mine = which == t
            row = rows[t]
            target = coupled.target_position[index[int(bodies[t])]]
            force = STIFFNESS * TOOL_MASS * (target - world.position[row])
            size = np.linalg.norm(force)
            if size > MAX_FORCE:
                force *= MAX_FORCE / size
            n = normal[mine].sum(axis=0)
            n /= max(np.linalg.norm(n), 1e-12)
            token = tokens[t]
            out.append((token, ForceFeedbackPdu(
                entity_id=self.tools[token].entity, force=tuple(force.tolist()),
                contact_point=tuple(point[mine].mean(axis=0).tolist()),
                contact_normal=tuple(n.tolist()), stiffness=STIFFNESS * TOOL_MASS,
                damping=DAMPING * TOOL_MASS, timestamp=now)))
        return out

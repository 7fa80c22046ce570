"""What the viewer marks besides poses: collision flashes, and haptic tools in contact.

Flashes come from Collision PDUs and are kept with the time they happened; every frame
carries those younger than ``FLASH_S`` with their age, so a page that drops frames still
sees every flash, faded by how late it is. A haptic tool's ForceFeedback goes by unicast to
its own client only, and a tool pressing or pushing steadily starts no new collision, so the
viewer finds contacts itself: a tool touches a body when its centre is within its radius
plus ``CONTACT_SLACK`` of the body's surface (the haptic renderer's distance fields of the
shapes the world file gives). The force arrow points along that surface's normal: the way
the body pushes the tool, which is the force the tool's user feels.
"""

from __future__ import annotations

import json
from collections import deque
from typing import Any

import numpy as np

from dve.client.remote import Frame, entity_key
from dve.client.viewer.scene import Roster, WorldScene
from dve.protocol.pdus import CollisionPdu
from dve.sim import quat
from dve.sim.errors import SimError
from dve.sim.haptics.shapes import DistanceField, field_for_shape

FLASH_S = 0.6  # s a collision flash stays visible
MAX_FLASHES = 256  # the newest are kept when a pile-up sends more
CONTACT_SLACK = 0.01  # m between the tool's sphere and a surface that still count as touching
MESH_FIELD_SPACING = 0.1  # m voxels of a mesh's distance field (built once, ~0.5 s for the ramp)


def impact_momentum(pdu: CollisionPdu) -> float:
    """Mass times relative speed (N s): how hard the hit was."""
    return float(pdu.mass) * float(np.linalg.norm(tuple(pdu.velocity)))


def collision_point(pdu: CollisionPdu, frame: Frame) -> np.ndarray | None:
    """World position of the contact (the PDU's location is relative to the issuer's centre)."""
    row = frame.find(entity_key(pdu.issuing_entity_id))
    return None if row < 0 else frame.position[row] + np.asarray(tuple(pdu.location))


class CollisionFlashes:
    """Recent collisions: where, when and how hard."""

    def __init__(self) -> None:
        self._recent: deque[tuple[float, float, float, float, float]] = deque(
            maxlen=MAX_FLASHES)

    def add(self, time: float, point: np.ndarray, strength: float) -> None:
        self._recent.append((time, *map(float, point), strength))

    def block(self, now: float) -> np.ndarray:
        """``(k, 5)``: x, y, z, age, strength of the flashes still showing."""
        while self._recent and now - self._recent[0][0] > FLASH_S:
            self._recent.popleft()
        if not self._recent:
            return np.zeros((0, 5), np.float32)
        rows = np.array(self._recent)
        return np.column_stack((rows[:, 1:4], now - rows[:, 0], rows[:, 4]))


class ToolContacts:
    """Tools touching something in a frame, from the distance fields of the shapes around."""

    def __init__(self, tool_radius: float) -> None:
        self.reach = tool_radius + CONTACT_SLACK
        self._fields: dict[str, DistanceField | None] = {}

    def _field(self, scene: WorldScene, shape: dict[str, Any]) -> DistanceField | None:
        key = json.dumps(shape, sort_keys=True)
        if key not in self._fields:
            sim_shape = scene.sim_shape(shape)
            try:
                self._fields[key] = (None if sim_shape is None
                                     else field_for_shape(sim_shape, MESH_FIELD_SPACING))
            except SimError:  # a shape the haptic renderer has no field for (capsules)
                self._fields[key] = None
        return self._fields[key]

    def block(self, frame: Frame, roster: Roster, scene: WorldScene) -> np.ndarray:
        """``(k, 5)``: a touching tool's frame row, the unit normal pushing it, and its
        centre's distance to that surface (m; negative inside, as extrapolation may put it)."""
        tools = np.flatnonzero(roster.categories == "tool")
        rows = []
        for tool in tools.tolist():  # a handful of tools, each with the few bodies near it
            centre = frame.position[tool]
            gap = np.linalg.norm(frame.position - centre, axis=1) - roster.bounds
            near = np.flatnonzero(gap < self.reach)
            best: tuple[float, np.ndarray] | None = None
            for row in near[near != tool].tolist():
                field = self._field(scene, roster.entries[row].shape)
                if field is None:
                    continue
                q = frame.orientation[row:row + 1]
                local = quat.rotate(quat.conjugate(q), (centre - frame.position[row])[None])
                distance, gradient = field.sample(local)
                if distance[0] < self.reach and (best is None or distance[0] < best[0]):
                    best = (float(distance[0]), quat.rotate(q, gradient)[0])
            if best is not None:
                normal = best[1] / max(float(np.linalg.norm(best[1])), 1e-12)
                rows.append((tool, *normal, best[0]))
        return np.array(rows, np.float32).reshape(-1, 5)

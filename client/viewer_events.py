"""What Collision PDUs show in the viewer: a flash where bodies met, a force arrow on a tool.

Flashes are kept with the time they happened, and every frame carries those younger than
``FLASH_S`` with their age: a page that drops frames still sees every flash, faded by how
late it is. A haptic tool's ForceFeedback goes by unicast to its own client only, so a
third party cannot see the force itself; what it can see is the contact. A Collision PDU
that involves a tool starts one, pinned to the other body (the contact point moves with
it), and the contact ends once the tool is farther than its radius plus ``CONTACT_SLACK``
from that point or either body is gone. The arrow points along the contact normal (the
push on the tool) and scales with the impact's momentum.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from dve.protocol.pdus import CollisionPdu

from .remote import Frame, entity_key

FLASH_S = 0.6  # s a collision flash stays visible
MAX_FLASHES = 256  # the newest are kept when a pile-up sends more
CONTACT_SLACK = 0.03  # m beyond the tool radius before a contact counts as over


@dataclass
class _Contact:
    other: int  # key of the body touched
    offset: np.ndarray  # contact point relative to that body's centre
    strength: float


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
    """Haptic tools touching something, keyed by the tool's entity key."""

    def __init__(self, tool_radius: float) -> None:
        self.reach = tool_radius + CONTACT_SLACK
        self._contacts: dict[int, _Contact] = {}

    def touch(self, pdu: CollisionPdu, frame: Frame, tools: set[int]) -> None:
        """Start (or renew) a contact if the collision involves one of ``tools``."""
        issuer, other = entity_key(pdu.issuing_entity_id), entity_key(pdu.colliding_entity_id)
        point = collision_point(pdu, frame)
        for tool, touched in ((issuer, other), (other, issuer)):
            row = frame.find(touched)
            if tool in tools and point is not None and row >= 0:
                self._contacts[tool] = _Contact(touched, point - frame.position[row],
                                                impact_momentum(pdu))

    def block(self, frame: Frame) -> np.ndarray:
        """``(k, 5)``: the tool's frame row, unit push direction, strength; ends stale ones."""
        rows = []
        for tool, contact in list(self._contacts.items()):
            at, other = frame.find(tool), frame.find(contact.other)
            if at < 0 or other < 0:
                del self._contacts[tool]
                continue
            centre = frame.position[at]
            away = centre - (frame.position[other] + contact.offset)
            distance = float(np.linalg.norm(away))
            if distance > self.reach:
                del self._contacts[tool]
                continue
            direction = away / distance if distance > 1e-9 else np.array([0.0, 0.0, 1.0])
            rows.append((at, *direction, contact.strength))
        return np.array(rows, np.float32).reshape(-1, 5)

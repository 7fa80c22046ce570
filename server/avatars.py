"""Avatar intents as arrays: each client's wish (velocity and yaw rate, or a tracked head pose)
becomes a kinematic pose target for the next step, for all avatars in one pass.

The server is authoritative: speeds are clamped, tracked poses are accepted only within a
step's reach of the avatar (a client cannot teleport its avatar through a wall).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from dve.sim import UnknownBodyError, World, quat
from dve.sim.orientation import quat_to_euler
from dve.sim.table import Column, ColumnSpec, RowTable

_X = np.array([1.0, 0.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])
#: A head that turned this far (rad, in pitch or roll) since it was last published is
#: published again: DIS's default orientation threshold, the one the body's dead
#: reckoning uses, so a nod shows as soon as a turn of the body would.
HEAD_THRESHOLD = float(np.radians(3.0))
#: An avatar's intent columns (a row's id is its world body id).
_COLUMNS: dict[str, ColumnSpec] = {
    "velocity": (float, (3,), 0.0),
    "yaw_rate": (float, (), 0.0),
    "tracked": (bool, (), False),
    "tracked_position": (float, (3,), 0.0),
    "tracked_orientation": (float, (4,), quat.IDENTITY),
    "head": (float, (2,), 0.0),
    "sent_head": (float, (2,), 0.0),  # the head as last made news
    "head_change": (np.uint8, (), 0),
}


def heading(orientation: tuple[float, float, float, float]) -> np.ndarray:
    """The yaw of a head pose, as a quaternion about world z.

    A head tracker drives a standing body: the avatar's capsule is what collides and what
    every client draws, so it turns with the head's heading (where its forward +x axis
    points on the ground) and stays upright; a nod or a tilt is the head's, not the body's.
    """
    q = np.asarray(orientation, float)
    norm = np.linalg.norm(q)
    if norm < 1e-9:
        return quat.IDENTITY.copy()
    q = q / norm
    forward = quat.rotate(q, _X)
    if np.hypot(forward[0], forward[1]) < 1e-6:
        crown = quat.rotate(q, _Z)  # looking straight down (up), the crown points ahead (back)
        forward = crown if forward[2] < 0 else -crown
    return quat.from_axis_angle(_Z, float(np.arctan2(forward[1], forward[0])))


def head_angles(orientation: tuple[float, float, float, float],
                upright: np.ndarray | None = None) -> np.ndarray:
    """Pitch and roll of a head pose relative to its :func:`heading` (``upright``, when the
    caller has it already): the elevation and rotation of the head as an articulated part
    of the upright body (DIS's theta and phi, about the body's y then x axis); zero for a
    degenerate pose."""
    q = np.asarray(orientation, float)
    norm = np.linalg.norm(q)
    if norm < 1e-9:
        return np.zeros(2)
    upright = heading(orientation) if upright is None else upright
    return quat_to_euler(quat.multiply(quat.conjugate(upright), q / norm))[1:]


class HeadPose(NamedTuple):
    """An avatar's head after a report: its angles, change indicator, and whether it moved
    past :data:`HEAD_THRESHOLD` since it was last published (then it is news)."""

    angles: np.ndarray  # (2,) pitch, roll (rad) relative to the body
    change: int  # DIS change indicator, counted mod 256
    moved: bool


class AvatarTable:
    """One row per avatar body: desired velocity, yaw rate, an optional tracked pose and the
    tracked head's pitch and roll (relative to the body, which keeps only the heading).

    A :class:`~dve.sim.table.RowTable` whose ids are the avatars' body ids: a body's row is
    a lookup, and the columns stay aligned through adds and removes.
    """

    velocity = Column("_intents")
    yaw_rate = Column("_intents")
    tracked = Column("_intents")
    tracked_position = Column("_intents")
    tracked_orientation = Column("_intents")
    head = Column("_intents")
    sent_head = Column("_intents")
    head_change = Column("_intents")

    def __init__(self) -> None:
        self.table = RowTable(8)
        self._intents = self.table.register("intents", _COLUMNS)

    def __len__(self) -> int:
        return self.table.count

    @property
    def body(self) -> np.ndarray:
        """The body of every row."""
        return self.table.ids

    def add(self, body: int) -> None:
        """A row for ``body`` (standing still, untracked)."""
        self.table.add(1, [body])

    def remove(self, body: int) -> None:
        """Drop ``body``'s row, if it has one."""
        row = self.table.find(body)
        if row[0] >= 0:
            self.table.remove(row)

    def _row(self, body: int) -> int:
        row = int(self.table.find(body)[0])
        if row < 0:
            raise UnknownBodyError(f"body {body} is no avatar")
        return row

    def control(self, body: int, velocity: tuple[float, float, float], yaw_rate: float) -> bool:
        """Take the wish; True when it differs from the one in force (a new intent)."""
        row = self._row(body)
        changed = bool(self.tracked[row] or self.yaw_rate[row] != yaw_rate
                       or (self.velocity[row] != velocity).any())
        self.velocity[row] = velocity
        self.yaw_rate[row] = yaw_rate
        self.tracked[row] = False
        return changed

    def track(self, body: int, position: tuple[float, float, float],
              orientation: tuple[float, float, float, float]) -> None:
        row = self._row(body)
        self.tracked[row] = True
        self.tracked_position[row] = position
        q = np.asarray(orientation, float)
        norm = np.linalg.norm(q)
        self.tracked_orientation[row] = q / norm if norm > 1e-9 else quat.IDENTITY

    def track_head(self, body: int, orientation: tuple[float, float, float, float],
                   upright: np.ndarray | None = None) -> HeadPose:
        """Take the head sensor's pose (``upright``: its heading, if known): its pitch and
        roll become the head's, and a turn past the threshold since the last news is news
        again (its change indicator counts it)."""
        row = self._row(body)
        self.head[row] = head_angles(orientation, upright)
        moved = bool(np.abs(self.head[row] - self.sent_head[row]).max() > HEAD_THRESHOLD)
        if moved:
            self.sent_head[row] = self.head[row]
            self.head_change[row:row + 1] += 1  # wraps at 256, as DIS counts it
        return HeadPose(self.head[row].copy(), int(self.head_change[row]), moved)

    def apply(self, world: World, dt: float, max_speed: float) -> None:
        """Set every avatar's kinematic target for a step of ``dt``."""
        if not len(self.body):
            return
        rows = world.rows(self.body)
        position = world.position[rows]
        speed = np.linalg.norm(self.velocity, axis=1)
        scale = np.where(speed > max_speed, max_speed / np.where(speed > 0, speed, 1.0), 1.0)
        target = position + self.velocity * scale[:, None] * dt
        yaw = np.clip(self.yaw_rate, -2 * np.pi, 2 * np.pi) * dt
        orientation = quat.multiply(quat.from_axis_angle(np.tile(_Z, (len(rows), 1)), yaw),
                                    world.orientation[rows])
        step = self.tracked_position - position
        reach = np.linalg.norm(step, axis=1)
        limit = max_speed * dt
        clamp = np.where(reach > limit, limit / np.where(reach > 0, reach, 1.0), 1.0)
        t = self.tracked[:, None]
        target = np.where(t, position + step * clamp[:, None], target)
        orientation = np.where(t, self.tracked_orientation, orientation)
        world.set_kinematic_target(self.body, target, orientation)

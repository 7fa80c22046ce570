"""Avatar intents as arrays: each client's wish (velocity and yaw rate, or a tracked head pose)
becomes a kinematic pose target for the next step, for all avatars in one pass.

The server is authoritative: speeds are clamped, tracked poses are accepted only within a
step's reach of the avatar (a client cannot teleport its avatar through a wall).
"""

from __future__ import annotations

import numpy as np

from dve.sim import World, quat

_X = np.array([1.0, 0.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])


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


class AvatarTable:
    """One row per avatar body: desired velocity, yaw rate and an optional tracked pose."""

    def __init__(self) -> None:
        self.body = np.zeros(0, np.int64)
        self.velocity = np.zeros((0, 3))
        self.yaw_rate = np.zeros(0)
        self.tracked = np.zeros(0, bool)
        self.tracked_position = np.zeros((0, 3))
        self.tracked_orientation = np.zeros((0, 4))

    def __len__(self) -> int:
        return len(self.body)

    def add(self, body: int) -> None:
        self.body = np.append(self.body, body)
        self.velocity = np.vstack((self.velocity, np.zeros(3)))
        self.yaw_rate = np.append(self.yaw_rate, 0.0)
        self.tracked = np.append(self.tracked, False)
        self.tracked_position = np.vstack((self.tracked_position, np.zeros(3)))
        self.tracked_orientation = np.vstack((self.tracked_orientation, quat.IDENTITY))

    def remove(self, body: int) -> None:
        keep = self.body != body
        for name in ("body", "velocity", "yaw_rate", "tracked", "tracked_position",
                     "tracked_orientation"):
            setattr(self, name, getattr(self, name)[keep])

    def _row(self, body: int) -> int:
        return int(np.flatnonzero(self.body == body)[0])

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

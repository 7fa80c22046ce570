"""Where tracked 6-DOF poses come from: synthetic motion, a BVH file, or a line protocol.

Every source answers ``sample(t)`` with one :class:`TrackerSample`: per sensor a position,
a unit quaternion ``(x, y, z, w)`` and whether it was measured (VRPN's tracker report
layout), plus buttons and analog channels. Sensor 0 is the head, 1 and 2 the hands.

The line protocol (stdin, or one UDP datagram of lines), one report per line, after VRPN::

    T <sensor> <x> <y> <z> <qx> <qy> <qz> <qw> [<timestamp>]
    B <button> <0|1>
    A <channel> <value>
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from dve.client.devices.bvh_motion import BvhMotion
from dve.client.errors import ClientError
from dve.sim import quat

HEAD, LEFT_HAND, RIGHT_HAND = 0, 1, 2
MAX_SENSORS = 64
MAX_BUTTONS = 256
MAX_ANALOG = 128
_Z = np.array([0.0, 0.0, 1.0])


class TrackerLineError(ClientError):
    """A line of the tracker line protocol that cannot be read."""


@dataclass
class TrackerSample:
    """One instant of every sensor; ``valid`` is False where no fresh measurement came."""

    time: float
    position: np.ndarray  # (S, 3)
    orientation: np.ndarray  # (S, 4)
    valid: np.ndarray  # (S,) bool
    buttons: tuple[bool, ...] = ()
    analog: tuple[float, ...] = ()

    @property
    def sensors(self) -> int:
        return len(self.position)


@dataclass
class SyntheticSource:
    """A person walking a circle: head bob at the step rate, hands swinging in opposition.

    Gait figures are the usual adult ones: 1.3 m/s, two steps per second, 2-3 cm of vertical
    head motion, arms swinging about ±20 cm at the hands.
    """

    radius: float = 3.0
    speed: float = 1.3
    height: float = 1.7
    step_rate: float = 2.0
    bob: float = 0.025
    swing: float = 0.2

    def sample(self, t: float) -> TrackerSample:
        angle = self.speed * t / self.radius
        heading = angle + math.pi / 2  # walking along the tangent
        centre = np.array([self.radius * math.cos(angle), self.radius * math.sin(angle), 0.0])
        forward = np.array([math.cos(heading), math.sin(heading), 0.0])
        left = np.array([-forward[1], forward[0], 0.0])
        phase = 2 * math.pi * self.step_rate / 2 * t  # one arm cycle per two steps
        head = centre + np.array([0.0, 0.0, self.height + self.bob * math.sin(
            2 * math.pi * self.step_rate * t)])
        swing = self.swing * math.sin(phase)
        shoulder = centre + np.array([0.0, 0.0, self.height - 0.45])
        hands = [shoulder + 0.25 * left + swing * forward,
                 shoulder - 0.25 * left - swing * forward]
        yaw = quat.from_axis_angle(_Z, heading)
        positions = np.array([head, *hands])
        orientations = np.tile(yaw, (3, 1))
        return TrackerSample(t, positions, orientations, np.ones(3, bool))


@dataclass
class BvhSource:
    """Plays a BVH clip in a loop; ``joints`` are the tracked ones, in sensor order."""

    motion: BvhMotion
    joints: list[int]

    @classmethod
    def of(cls, motion: BvhMotion, names: list[str]) -> BvhSource:
        return cls(motion, [motion.index(name) for name in names])

    def sample(self, t: float) -> TrackerSample:
        p, q = self.motion.pose(t, self.joints)
        return TrackerSample(t, p, q, np.ones(len(self.joints), bool))


@dataclass
class LineSource:
    """Reports from a device bridge as text lines; holds the latest value per sensor."""

    sensors: int = 3
    position: np.ndarray = field(init=False)
    orientation: np.ndarray = field(init=False)
    fresh: np.ndarray = field(init=False)
    stamp: np.ndarray = field(init=False)
    buttons: list[bool] = field(default_factory=list)
    analog: list[float] = field(default_factory=list)
    rejected: int = 0

    def __post_init__(self) -> None:
        if not 1 <= self.sensors <= MAX_SENSORS:
            raise TrackerLineError(f"sensor count {self.sensors} outside 1..{MAX_SENSORS}")
        self.position = np.zeros((self.sensors, 3))
        self.orientation = np.tile(quat.IDENTITY, (self.sensors, 1))
        self.fresh = np.zeros(self.sensors, bool)
        self.stamp = np.zeros(self.sensors)

    def feed(self, text: str, now: float) -> None:
        """Take lines; a bad line is counted and skipped, never fatal."""
        for line in text.splitlines():
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            try:
                self._line(line.split(), now)
            except TrackerLineError:
                self.rejected += 1

    def _line(self, words: list[str], now: float) -> None:
        kind = words[0].upper()
        try:
            numbers = [float(w) for w in words[1:]]
        except ValueError:
            raise TrackerLineError(f"not numbers: {' '.join(words)}") from None
        if not all(map(math.isfinite, numbers)) or not numbers:
            raise TrackerLineError(f"bad values: {' '.join(words)}")
        index = int(numbers[0])
        if kind == "T" and len(numbers) in (8, 9) and 0 <= index < self.sensors:
            q = np.array(numbers[4:8])
            norm = float(np.linalg.norm(q))
            if norm < 1e-6:
                raise TrackerLineError("zero quaternion")
            self.position[index] = numbers[1:4]
            self.orientation[index] = q / norm
            self.stamp[index] = numbers[8] if len(numbers) == 9 else now
            self.fresh[index] = True
        elif kind == "B" and len(numbers) == 2 and 0 <= index < MAX_BUTTONS:
            self.buttons.extend([False] * (index + 1 - len(self.buttons)))
            self.buttons[index] = numbers[1] != 0
        elif kind == "A" and len(numbers) == 2 and 0 <= index < MAX_ANALOG:
            self.analog.extend([0.0] * (index + 1 - len(self.analog)))
            self.analog[index] = numbers[1]
        else:
            raise TrackerLineError(f"unknown report: {' '.join(words)}")

    def sample(self, t: float) -> TrackerSample:
        """The latest reports; a sensor counts as measured once per fresh report."""
        out = TrackerSample(t, self.position.copy(), self.orientation.copy(), self.fresh.copy(),
                            tuple(self.buttons), tuple(self.analog))
        self.fresh[:] = False
        return out

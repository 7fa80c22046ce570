"""Scripted avatar behaviours, so an avatar client runs headless.

Each behaviour maps (time, own position, what the client sees) to a desired velocity and
yaw rate, which the client sends as AvatarControl; the server stays authoritative. Specs
as given on the command line: ``wander``, ``circle``, ``follow ID``, ``patrol FILE``.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from dve.client.errors import ClientError, PatrolFileError
from dve.client.remote import Frame, entity_key

DEFAULT_SPEED = 1.5  # m/s, a walk


class BotSpecError(ClientError):
    """A ``--bot`` value that names no behaviour or lacks its argument."""


class Behaviour(Protocol):
    def steer(self, now: float, me: np.ndarray | None, frame: Frame) -> tuple[np.ndarray, float]:
        """Desired world velocity (3,) and yaw rate for the avatar at ``me``."""
        ...


def _toward(me: np.ndarray, target: np.ndarray, speed: float, stop: float) -> np.ndarray:
    offset = np.asarray(target, float) - me
    offset[2] = 0.0
    distance = float(np.linalg.norm(offset))
    if distance <= stop:
        return np.zeros(3)
    return offset / distance * min(speed, distance - stop)


@dataclass
class Wander:
    """Walk in a random direction, pick a new one every few seconds, stay near home."""

    speed: float = DEFAULT_SPEED
    home_radius: float = 20.0
    turn_every: float = 3.0
    rng: random.Random = field(default_factory=random.Random)
    _heading: float = 0.0
    _next_turn: float = -1.0
    _home: np.ndarray | None = None

    def steer(self, now: float, me: np.ndarray | None, frame: Frame) -> tuple[np.ndarray, float]:
        if me is None:
            return np.zeros(3), 0.0
        if self._home is None:
            self._home = me.copy()
        if now >= self._next_turn:
            self._next_turn = now + self.turn_every * (0.5 + self.rng.random())
            away = me - self._home
            if np.hypot(away[0], away[1]) > self.home_radius:
                self._heading = math.atan2(-away[1], -away[0])  # head home
            else:
                self._heading = self.rng.uniform(-math.pi, math.pi)
        v = self.speed * np.array([math.cos(self._heading), math.sin(self._heading), 0.0])
        return v, 0.0


@dataclass
class Circle:
    """Walk a circle of ``radius`` around the point where the avatar started."""

    radius: float = 5.0
    speed: float = DEFAULT_SPEED
    _centre: np.ndarray | None = None

    def steer(self, now: float, me: np.ndarray | None, frame: Frame) -> tuple[np.ndarray, float]:
        if me is None:
            return np.zeros(3), 0.0
        if self._centre is None:
            self._centre = me - np.array([self.radius, 0.0, 0.0])
        r = me - self._centre
        r[2] = 0.0
        distance = max(float(np.linalg.norm(r)), 1e-6)
        radial = r / distance
        tangent = np.array([-radial[1], radial[0], 0.0])
        correction = (self.radius - distance) * radial  # back onto the circle
        return self.speed * tangent + correction, self.speed / self.radius


@dataclass
class Follow:
    """Keep ``distance`` behind the entity ``target`` (packed key); wait while unseen."""

    target: int
    speed: float = 2.0 * DEFAULT_SPEED
    distance: float = 2.0

    def steer(self, now: float, me: np.ndarray | None, frame: Frame) -> tuple[np.ndarray, float]:
        row = frame.find(self.target)
        if me is None or row < 0:
            return np.zeros(3), 0.0
        return _toward(me, frame.position[row], self.speed, self.distance), 0.0


@dataclass
class Patrol:
    """Walk the waypoints in order, round and round."""

    waypoints: np.ndarray  # (k, 3)
    speed: float = DEFAULT_SPEED
    reach: float = 0.5
    index: int = 0

    def steer(self, now: float, me: np.ndarray | None, frame: Frame) -> tuple[np.ndarray, float]:
        if me is None:
            return np.zeros(3), 0.0
        target = self.waypoints[self.index]
        if np.hypot(*(target - me)[:2]) <= self.reach:
            self.index = (self.index + 1) % len(self.waypoints)
            target = self.waypoints[self.index]
        return _toward(me, target, self.speed, 0.0), 0.0


def load_patrol(path: str | Path) -> np.ndarray:
    """Waypoints from a text file: one ``x y [z]`` (or comma-separated) per line, # comments."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise PatrolFileError(f"cannot read patrol file {path}: {exc.strerror}") from exc
    points = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].replace(",", " ").split()
        if not line:
            continue
        try:
            values = [float(v) for v in line]
        except ValueError as exc:
            raise PatrolFileError(f"{path}:{number}: not numbers: {' '.join(line)}") from exc
        if len(values) not in (2, 3) or not all(map(math.isfinite, values)):
            raise PatrolFileError(f"{path}:{number}: want 'x y' or 'x y z'")
        points.append(values + [0.0] * (3 - len(values)))
    if not points:
        raise PatrolFileError(f"patrol file {path} holds no waypoints")
    return np.array(points)


def parse_entity(text: str) -> int:
    """Packed key of ``SITE:APP:ENTITY`` (or ``SITE.APP.ENTITY``)."""
    parts = text.replace(".", ":").split(":")
    if len(parts) != 3 or not all(p.isdigit() for p in parts):
        raise BotSpecError(f"entity {text!r} is not SITE:APP:ENTITY")
    return entity_key(tuple(int(p) for p in parts))


def make_bot(spec: str, rng: random.Random | None = None) -> Behaviour:
    """The behaviour a ``--bot`` value names: wander | circle | follow ID | patrol FILE."""
    name, _, argument = spec.strip().replace("=", " ").partition(" ")
    argument = argument.strip()
    if name == "wander":
        return Wander(rng=rng or random.Random())
    if name == "circle":
        return Circle(radius=float(argument)) if argument else Circle()
    if name == "follow":
        if not argument:
            raise BotSpecError("follow needs the entity to follow: --bot 'follow SITE:APP:ENTITY'")
        return Follow(parse_entity(argument))
    if name == "patrol":
        if not argument:
            raise BotSpecError("patrol needs a waypoint file: --bot 'patrol FILE'")
        return Patrol(load_patrol(argument))
    raise BotSpecError(f"unknown bot {name!r}: wander, circle, follow ID or patrol FILE")

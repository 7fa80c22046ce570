"""Haptic device drivers: what the servo loop reads the tool from and writes forces to.

A driver reports the tool tip (position, orientation, velocity, buttons) and takes the force
to render. :class:`VirtualDevice` follows a scripted path (no hardware here: a press, a
circle, or pushing a box to and fro) and records the forces it was given;
:class:`UdpBridgeDevice` talks to a bridge process for a real device with one text line
per datagram: ``P x y z [qx qy qz qw] [buttons]`` in, and
``F fx fy fz`` back to the bridge's address.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from dve.protocol.transport import open_unicast_socket

Vec3 = tuple[float, float, float]


@dataclass
class ToolState:
    position: Vec3 = (0.0, 0.0, 0.0)
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    velocity: Vec3 = (0.0, 0.0, 0.0)
    buttons: tuple[bool, ...] = ()


class HapticDevice(Protocol):
    def read(self, now: float) -> ToolState: ...

    def write(self, force: Vec3) -> None: ...

    def close(self) -> None: ...


def press_path(start: Vec3, depth: float = 0.05, period: float = 2.0) -> Callable[[float], Vec3]:
    """Down ``depth`` below ``start`` and back, a raised-cosine stroke every ``period`` s."""

    def at(t: float) -> Vec3:
        s = 0.5 - 0.5 * math.cos(2.0 * math.pi * t / period)
        return (start[0], start[1], start[2] - depth * s)

    return at


def circle_path(centre: Vec3, radius: float = 0.05, period: float = 2.0
                ) -> Callable[[float], Vec3]:
    """A horizontal circle (stroking across a surface)."""

    def at(t: float) -> Vec3:
        a = 2.0 * math.pi * t / period
        return (centre[0] + radius * math.cos(a), centre[1] + radius * math.sin(a), centre[2])

    return at


def waypoint_path(points: Sequence[Vec3], durations: Sequence[float]) -> Callable[[float], Vec3]:
    """A closed loop through ``points``: segment ``i`` runs from point ``i`` to the next in
    ``durations[i]`` s, raised-cosine eased, so the tool rests at every corner (no kick)."""
    if len(points) < 2 or len(durations) != len(points):
        raise ValueError("a waypoint loop needs two or more points and one duration each")
    ends = np.cumsum(durations)
    corners = np.asarray(points, float)
    period = float(ends[-1])

    def at(t: float) -> Vec3:
        t %= period
        i = min(int(np.searchsorted(ends, t, side="right")), len(corners) - 1)
        start = ends[i] - durations[i]
        s = 0.5 - 0.5 * math.cos(math.pi * (t - start) / durations[i])
        p = corners[i] + s * (corners[(i + 1) % len(corners)] - corners[i])
        return (float(p[0]), float(p[1]), float(p[2]))

    return at


def push_path(centre: Vec3, half_extents: Vec3, stroke: float = 0.35, gap: float = 0.1,
              push_time: float = 1.5, move_time: float = 1.0) -> Callable[[float], Vec3]:
    """Push a box along +x by about ``stroke - gap``, go over it, push it back; repeat.

    The tool starts ``gap`` beside the -x face, low (below the centre of mass, so the box
    slides instead of tipping), strokes ``stroke`` along +x, backs off, lifts well over the
    box (the coupled tool sags and lags its target by centimetres), comes down ``gap`` past
    where the +x face can be at most and pushes back as far: the box shuttles around its
    place, so an unattended demo keeps pushing it for ever.
    """
    x, y, z = centre
    hx, hz = half_extents[0], half_extents[2]
    low, high = z - 0.4 * hz, z + hz + 2.5 * gap
    near, far = x - hx - gap, x + hx + gap + stroke
    back = 0.5 * gap
    points = []
    for start, other, sign in ((near, far, 1.0), (far, near, -1.0)):
        end = start + sign * stroke
        points += [(start, y, low), (end, y, low), (end - sign * back, y, low),
                   (end - sign * back, y, high), (other, y, high)]
    durations = [push_time, 0.5 * move_time, move_time, move_time, move_time] * 2
    return waypoint_path(points, durations)


@dataclass
class VirtualDevice:
    """A scripted tool: ``path(t)`` gives the tip; velocity by central difference."""

    path: Callable[[float], Vec3]
    t0: float | None = None
    last_force: Vec3 = (0.0, 0.0, 0.0)
    forces_written: int = 0
    peak_force: float = 0.0
    _step: float = field(default=1e-4, repr=False)

    def read(self, now: float) -> ToolState:
        if self.t0 is None:
            self.t0 = now
        t = now - self.t0
        p = self.path(t)
        a, b = self.path(t - self._step), self.path(t + self._step)
        v = tuple((bj - aj) / (2 * self._step) for aj, bj in zip(a, b, strict=True))
        return ToolState(p, (0.0, 0.0, 0.0, 1.0), v)  # type: ignore[arg-type]

    def write(self, force: Vec3) -> None:
        self.last_force = force
        self.forces_written += 1
        self.peak_force = max(self.peak_force, math.sqrt(sum(f * f for f in force)))

    def close(self) -> None:
        pass


class UdpBridgeDevice:
    """A real device behind a bridge process; non-blocking, so the servo never waits on it."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.sock = open_unicast_socket(port, host)
        self.state = ToolState()
        self.peer: tuple[str, int] | None = None
        self.rejected = 0
        self._last: tuple[float, Vec3] | None = None

    def read(self, now: float) -> ToolState:
        while True:
            try:
                data, self.peer = self.sock.recvfrom(512)
            except (BlockingIOError, InterruptedError):
                return self.state
            self._parse(data, now)

    def _parse(self, data: bytes, now: float) -> None:
        words = data.decode("ascii", "replace").split()
        try:
            if not words or words[0] != "P" or len(words) < 4:
                raise ValueError(data[:40])
            numbers = [float(w) for w in words[1:8]]
            if not all(map(math.isfinite, numbers)):
                raise ValueError(data[:40])
        except ValueError:
            self.rejected += 1
            return
        p = (numbers[0], numbers[1], numbers[2])
        q = tuple(numbers[3:7]) if len(numbers) >= 7 else (0.0, 0.0, 0.0, 1.0)
        buttons = tuple(c == "1" for c in words[8]) if len(words) > 8 else ()
        v: Vec3 = (0.0, 0.0, 0.0)
        if self._last is not None and now > self._last[0]:
            dt = now - self._last[0]
            v = tuple((a - b) / dt for a, b in zip(p, self._last[1], strict=True))  # type: ignore[assignment]
        self._last = (now, p)
        self.state = ToolState(p, q, v, buttons)  # type: ignore[arg-type]

    def write(self, force: Vec3) -> None:
        if self.peer is not None:
            line = f"F {force[0]:.5f} {force[1]:.5f} {force[2]:.5f}".encode()
            with contextlib.suppress(OSError):  # a full buffer loses one sample, not the loop
                self.sock.sendto(line, self.peer)

    def close(self) -> None:
        self.sock.close()


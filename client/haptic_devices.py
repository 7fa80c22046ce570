"""Haptic device drivers: what the servo loop reads the tool from and writes forces to.

A driver reports the tool tip (position, orientation, velocity, buttons) and takes the force
to render. :class:`VirtualDevice` follows a scripted path (no hardware here) and records
the forces it was given; :class:`UdpBridgeDevice` talks to a bridge process for a real
device with one text line per datagram: ``P x y z [qx qy qz qw] [buttons]`` in, and
``F fx fy fz`` back to the bridge's address.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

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


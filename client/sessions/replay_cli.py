"""``dve replay``'s options and the reading of its arguments: speeds (``10x``, ``max``),
times (seconds, ``HH:MM:SS`` on the recording's first day, ISO 8601) and ``ADDR:PORT``
destinations, each refused with a :class:`ReplayError` that says what was wrong.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import math
import re
from dataclasses import dataclass

from dve.client.sessions.replay_sources import ReplayError

_ADDRESS = re.compile(r"^\d{1,3}(\.\d{1,3}){3}:\d{1,5}$")



@dataclass(frozen=True)
class ReplayOptions:
    """How to replay. ``speed`` is a factor (0.1 .. 1000) or ``math.inf`` for as fast as
    possible; ``start``/``end`` are seconds from the session's start."""

    speed: float = 1.0
    start: float = 0.0
    end: float | None = None
    loop: bool = False
    exercise: int | None = None
    #: Send every datagram to this (address, port) instead of its multicast group.
    destination: tuple[str, int] | None = None
    #: The capture's UDP port that carries DIS (pcap sources only).
    port: int | None = None
    interface: str = "127.0.0.1"
    rewrite_timestamps: bool = True
    #: Answer Join and serve snapshots like a server (needs the control/snapshot ports).
    serve: bool = True
    #: At the end, stay (paused) for a seek instead of returning: what a viewer wants.
    hold_at_end: bool = False
    control_port: int = 3001
    snapshot_port: int = 3002
    keyboard: bool = False
    progress: bool = False

    def __post_init__(self) -> None:
        if not (0.1 <= self.speed <= 1000.0 or self.speed == math.inf):
            raise ReplayError(f"speed {self.speed} outside 0.1 .. 1000 (or max)")
        if self.start < 0 or (self.end is not None and self.end < self.start):
            raise ReplayError(f"replay window {self.start} .. {self.end} s is empty")
        if self.exercise is not None and not 0 <= self.exercise <= 255:
            raise ReplayError(f"exercise {self.exercise} outside 0..255")


def parse_speed(text: str) -> float:
    """``1``, ``0.5``, ``10x`` or ``max``."""
    text = text.strip().lower()
    if text in ("max", "inf"):
        return math.inf
    text = text.removesuffix("x")
    try:
        return float(text)
    except ValueError:
        raise ReplayError(f"speed {text!r} is not a number or 'max'") from None


def is_destination(text: str) -> bool:
    """True for ``A.B.C.D:PORT`` (a unicast destination), False for a time."""
    return bool(_ADDRESS.match(text.strip()))


def parse_time(text: str, start_time: float) -> float:
    """Seconds from a session's start for ``12.5`` (seconds), ``HH:MM:SS[.f]`` (UTC wall
    clock on the recording's first day) or an ISO 8601 date-time (UTC unless it says)."""
    text = text.strip()
    with contextlib.suppress(ValueError):
        return float(text)
    begin = dt.datetime.fromtimestamp(start_time, dt.UTC)
    try:
        if "T" in text or "-" in text:
            moment = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
            if moment.tzinfo is None:
                moment = moment.replace(tzinfo=dt.UTC)
        else:
            clock = dt.time.fromisoformat(text)
            moment = dt.datetime.combine(begin.date(), clock, dt.UTC)
    except ValueError:
        raise ReplayError(f"time {text!r} is not seconds, HH:MM:SS or an ISO date-time") \
            from None
    return max(0.0, moment.timestamp() - start_time)

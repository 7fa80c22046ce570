"""Steering an avatar from the terminal: arrows or WASD, space to stop; q quits.

The keys come from the shared reader (:class:`dve.client.terminal_input.KeyReader`: cbreak
mode for the client's lifetime, restored afterwards, the event loop reading stdin); this
module is only the key map.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import sys

import numpy as np

from dve.client.console.bots import DEFAULT_SPEED
from dve.client.remote import Frame
from dve.client.terminal_input import QUIT_KEYS, InputEvent, Key, KeyReader

#: Key names to a unit direction (x east, y north) or None for stop.
KEYS: dict[str, tuple[float, float] | None] = {
    "w": (0.0, 1.0), "up": (0.0, 1.0),
    "s": (0.0, -1.0), "down": (0.0, -1.0),
    "d": (1.0, 0.0), "right": (1.0, 0.0),
    "a": (-1.0, 0.0), "left": (-1.0, 0.0),
    " ": None,
}


def terminal_is_ours() -> bool:
    """stdin is a terminal and this process is in its foreground: a client started with
    ``&`` must not touch the terminal (the kernel would stop it with SIGTTOU/SIGTTIN)."""
    fd = sys.stdin.fileno()
    try:
        return os.isatty(fd) and os.tcgetpgrp(fd) == os.getpgrp()
    except OSError:
        return False


class QuitKeys:
    """q sets ``quit``: the only key of an observer or a bot's client (and the keyboard's
    way out)."""

    def __init__(self) -> None:
        self.quit = asyncio.Event()
        self.reader = KeyReader(self.on_event)

    def press(self, data: bytes) -> None:
        """The terminal's bytes (escape sequences for arrows included)."""
        self.reader.feed(data)

    def on_event(self, event: InputEvent) -> None:
        if isinstance(event, Key) and event.name in QUIT_KEYS:
            self.quit.set()

    def attached(self) -> contextlib.AbstractContextManager[None]:
        """Read keys from the terminal on stdin while the ``with`` body runs."""
        return self.reader.attached()


class Keyboard(QuitKeys):
    """A behaviour whose velocity is the last direction key pressed."""

    def __init__(self, speed: float = DEFAULT_SPEED) -> None:
        super().__init__()
        self.speed = speed
        self.direction = np.zeros(3)

    def on_event(self, event: InputEvent) -> None:
        if isinstance(event, Key) and event.name.lower() in KEYS:
            direction = KEYS[event.name.lower()]
            self.direction = np.zeros(3) if direction is None else np.array([*direction, 0.0])
        super().on_event(event)

    def steer(self, now: float, me: np.ndarray | None, frame: Frame) -> tuple[np.ndarray, float]:
        return self.speed * self.direction, 0.0

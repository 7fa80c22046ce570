"""Steering an avatar from the terminal: arrows or WASD, space to stop.

The terminal is put in cbreak mode (keys arrive one by one, no echo) for the client's
lifetime and restored afterwards; the event loop reads stdin when it is readable.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import sys
import termios
import tty
from collections.abc import Iterator

import numpy as np

from dve.client.console.bots import DEFAULT_SPEED
from dve.client.remote import Frame

#: Key bytes to a unit direction (x east, y north) or None for stop.
KEYS: dict[bytes, tuple[float, float] | None] = {
    b"w": (0.0, 1.0), b"\x1b[A": (0.0, 1.0),
    b"s": (0.0, -1.0), b"\x1b[B": (0.0, -1.0),
    b"d": (1.0, 0.0), b"\x1b[C": (1.0, 0.0),
    b"a": (-1.0, 0.0), b"\x1b[D": (-1.0, 0.0),
    b" ": None,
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

    def press(self, data: bytes) -> None:
        if b"q" in data or b"\x03" in data:
            self.quit.set()

    @contextlib.contextmanager
    def attached(self) -> Iterator[None]:
        """Read keys from the terminal on stdin while the ``with`` body runs."""
        fd = sys.stdin.fileno()
        saved = termios.tcgetattr(fd)
        loop = asyncio.get_running_loop()
        tty.setcbreak(fd)
        loop.add_reader(fd, lambda: self.press(os.read(fd, 16)))
        try:
            yield
        finally:
            loop.remove_reader(fd)
            termios.tcsetattr(fd, termios.TCSADRAIN, saved)


class Keyboard(QuitKeys):
    """A behaviour whose velocity is the last direction key pressed."""

    def __init__(self, speed: float = DEFAULT_SPEED) -> None:
        super().__init__()
        self.speed = speed
        self.direction = np.zeros(3)

    def press(self, data: bytes) -> None:
        """Apply the keys in ``data`` (escape sequences for arrows included)."""
        for key, direction in KEYS.items():
            if key in data:
                self.direction = np.zeros(3) if direction is None else np.array([*direction, 0.0])
        super().press(data)

    def steer(self, now: float, me: np.ndarray | None, frame: Frame) -> tuple[np.ndarray, float]:
        return self.speed * self.direction, 0.0

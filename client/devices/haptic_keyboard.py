"""A haptic device steered from the terminal: keys and the mouse move the tool.

Keys: arrows or WASD move the tool in the horizontal plane (x east, y north), R/F or
PgUp/PgDn up and down, one ``step`` per press (a held key repeats); space toggles the
device button; q quits. Mouse (xterm SGR reporting, where the terminal has it): drag with
the left button to move in the horizontal plane, the wheel moves up and down, the right
button is the device button while held.

The terminal is read by the client's event loop through the shared
:class:`~dve.client.terminal_input.KeyReader` (this module is only the key and mouse map),
but the servo runs in a forked process (:mod:`.servo_process`), so the target crosses over
in a small shared array made before the fork. The servo glides the tool toward it at
``max_speed``. The tool never jumps when a key is pressed, and a burst of key repeats
cannot kick the device.
"""

from __future__ import annotations

import asyncio
import math
import multiprocessing as mp
from dataclasses import dataclass, field

import numpy as np

from dve.client.devices.haptic_drivers import ToolState
from dve.client.terminal_input import QUIT_KEYS, WHEEL, InputEvent, Key, KeyReader, Mouse

Vec3 = tuple[float, float, float]
HELP = ("arrows/WASD move, R/F or PgUp/PgDn up/down, space toggles the button, "
        "drag with the mouse, wheel up/down, q quits")
KEY_MOVES: dict[str, Vec3] = {
    "up": (0.0, 1.0, 0.0), "w": (0.0, 1.0, 0.0),
    "down": (0.0, -1.0, 0.0), "s": (0.0, -1.0, 0.0),
    "right": (1.0, 0.0, 0.0), "d": (1.0, 0.0, 0.0),
    "left": (-1.0, 0.0, 0.0), "a": (-1.0, 0.0, 0.0),
    "pageup": (0.0, 0.0, 1.0), "r": (0.0, 0.0, 1.0),
    "pagedown": (0.0, 0.0, -1.0), "f": (0.0, 0.0, -1.0),
}
LEFT, RIGHT = 0, 2
#: A character cell is about twice as tall as it is wide: a row moves the tool twice as far.
ROW_ASPECT = 2.0


@dataclass
class ToolControl:
    """What the keys and the mouse ask of the tool: a target, the button, quit.

    The target stays within ``reach`` metres of where it started on each axis (a real
    device has a workspace too), so a stuck key cannot send the tool across the world.
    """

    start: Vec3
    step: float = 0.01  # m per key press or wheel notch
    drag_scale: float = 0.005  # m per character column of mouse drag
    reach: float = 1.0
    button: bool = False
    quit: bool = False
    target: np.ndarray = field(init=False)
    _drag: tuple[int, int] | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        self.target = np.array(self.start, float)

    def apply(self, event: InputEvent) -> None:
        if isinstance(event, Key):
            self._key(event.name)
        else:
            self._mouse(event)

    def _key(self, name: str) -> None:
        if name in QUIT_KEYS:
            self.quit = True
        elif name == " ":
            self.button = not self.button
        else:
            move = KEY_MOVES.get(name.lower())
            if move is not None:
                self._move(np.array(move) * self.step)

    def _mouse(self, m: Mouse) -> None:
        if m.button in (WHEEL, WHEEL + 1):
            self._move(np.array([0.0, 0.0, self.step if m.button == WHEEL else -self.step]))
        elif m.button == RIGHT and not m.motion:
            self.button = m.pressed
        elif m.button == LEFT and m.pressed:
            if m.motion and self._drag is not None:
                columns, rows = m.column - self._drag[0], m.row - self._drag[1]
                # screen rows grow downwards, y grows northwards (up the screen)
                self._move(np.array([columns, -rows * ROW_ASPECT, 0.0]) * self.drag_scale)
            self._drag = (m.column, m.row)
        elif not m.pressed:
            self._drag = None

    def _move(self, delta: np.ndarray) -> None:
        start = np.asarray(self.start)
        self.target = np.clip(self.target + delta, start - self.reach, start + self.reach)


class TerminalDevice:
    """The :class:`HapticDevice` the terminal steers; :meth:`feed` takes the terminal's
    bytes (client side), :meth:`read`/:meth:`write` serve the servo loop."""

    def __init__(self, start: Vec3, max_speed: float = 0.5, step: float = 0.01) -> None:
        self.control = ToolControl(start, step=step)
        self.reader = KeyReader(self.control.apply)
        self.max_speed = max_speed
        self.quit = asyncio.Event()
        self._shared = mp.get_context("fork").RawArray("d", 4)  # target x, y, z; button
        self._publish()
        self._position = np.array(start, float)
        self._last: float | None = None
        self.last_force: Vec3 = (0.0, 0.0, 0.0)

    # ------------------------------------------------------------------ client side
    def feed(self, data: bytes) -> None:
        self.reader.feed(data)
        self._publish()
        if self.control.quit:
            self.quit.set()

    def _publish(self) -> None:
        # a read between two of these stores sees a target one key step off for one tick;
        # the glide below bounds what that can do
        self._shared[0:3] = self.control.target.tolist()
        self._shared[3] = float(self.control.button)

    # ------------------------------------------------------------------ servo side
    def read(self, now: float) -> ToolState:
        target = np.array(self._shared[0:3])
        velocity = np.zeros(3)
        if self._last is not None and now > self._last:
            dt = now - self._last
            offset = target - self._position
            distance = math.sqrt(float(offset @ offset))
            reach = self.max_speed * dt
            step = offset if distance <= reach else offset * (reach / distance)
            self._position = self._position + step
            velocity = step / dt
        self._last = now
        p, v = self._position, velocity
        return ToolState((float(p[0]), float(p[1]), float(p[2])), (0.0, 0.0, 0.0, 1.0),
                         (float(v[0]), float(v[1]), float(v[2])), (self._shared[3] > 0.5,))

    def write(self, force: Vec3) -> None:
        self.last_force = force

    def close(self) -> None:
        pass  # the terminal belongs to :func:`terminal_input`, which restores it

"""Keys and mouse from a terminal: bytes in, events out, and the terminal mode around it.

A terminal in cbreak mode sends a key as its character, arrows and page keys as escape
sequences (``ESC [ A``, ``ESC O A`` in application mode, ``ESC [ 5 ~``), and, once mouse
reporting is on, the mouse as xterm's SGR 1006 reports ``ESC [ < b ; column ; row M``
(``m`` for a release; ``b`` has 32 added for motion and 64 for the wheel). A read may end
mid-sequence, so :class:`TerminalParser` keeps the unfinished tail for the next bytes.
:func:`terminal_input` puts the terminal in that mode for a ``with`` body and always
restores it, whatever the body raises.

This is the one key reader: the console's avatar keys and its q, the haptic tool's keys and
mouse, and a replay's transport keys each give :class:`KeyReader` their own key map (a
callback per event) instead of reading and matching the terminal's bytes themselves.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import sys
import termios
import tty
from collections.abc import Callable, Iterator
from dataclasses import dataclass

ESC = 0x1B
#: Mouse reporting on: clicks (1000), motion while a button is held (1002), SGR coordinates
#: (1006, no 223-column limit); the reverse order turns it off.
MOUSE_ON = b"\x1b[?1000h\x1b[?1002h\x1b[?1006h"
MOUSE_OFF = b"\x1b[?1006l\x1b[?1002l\x1b[?1000l"
#: An escape sequence longer than this is line noise, not a key: dropped.
MAX_SEQUENCE = 32
_CSI_KEYS = {b"A": "up", b"B": "down", b"C": "right", b"D": "left", b"H": "home", b"F": "end",
             b"5~": "pageup", b"6~": "pagedown"}
_SGR_MOUSE = re.compile(rb"<(\d+);(\d+);(\d+)([Mm])")
_CSI_END = re.compile(rb"[\x40-\x7e]")
_MODIFIERS = re.compile(rb"1;\d+")
MOTION, WHEEL = 32, 64
#: Keys that quit every terminal program of dve (Ctrl-C arrives as a byte only where the
#: terminal does not turn it into SIGINT).
QUIT_KEYS = frozenset({"q", "\x03"})


@dataclass(frozen=True)
class Key:
    """A key: its character (case kept), or ``up``/``down``/``left``/``right``/``pageup``/..."""

    name: str


@dataclass(frozen=True)
class Mouse:
    """One SGR mouse report; ``button`` 0 left, 1 middle, 2 right, 64/65 wheel up/down."""

    button: int
    column: int
    row: int
    pressed: bool  # False: the button was released
    motion: bool  # moved with the button held


InputEvent = Key | Mouse


class TerminalParser:
    """Bytes from the terminal to events; counts what it could not read (``unknown``)."""

    def __init__(self) -> None:
        self._pending = b""
        self.unknown = 0

    def feed(self, data: bytes) -> list[InputEvent]:
        buf = self._pending + data
        events: list[InputEvent] = []
        i = 0
        while i < len(buf):
            if buf[i] != ESC:
                events.append(Key(chr(buf[i])))
                i += 1
                continue
            event, used = self._escape(buf[i:])
            if used == 0:
                break  # an unfinished sequence: wait for the rest
            if event is not None:
                events.append(event)
            i += used
        self._pending = buf[i:]
        return events

    def _escape(self, seq: bytes) -> tuple[InputEvent | None, int]:
        """The event at an ESC and the bytes it used (0: incomplete)."""
        if len(seq) < 2:
            return None, 0
        if seq[1:2] == b"O":  # SS3: arrows in application cursor mode
            if len(seq) < 3:
                return None, 0
            name = _CSI_KEYS.get(seq[2:3])
            return self._known(Key(name) if name else None), 3
        if seq[1:2] != b"[":
            return Key("escape"), 1  # a lone Esc (or Alt+key): the next byte stands alone
        end = _CSI_END.search(seq, 2)
        if end is None:
            if len(seq) > MAX_SEQUENCE:
                self.unknown += 1
                return None, len(seq)
            return None, 0
        body = seq[2:end.end()]
        used = end.end()
        mouse = _SGR_MOUSE.fullmatch(body)
        if mouse is not None:
            code, column, row = (int(g) for g in mouse.groups()[:3])
            button = code & ~(MOTION | 0b11100)  # drop motion and shift/alt/ctrl bits
            return Mouse(button, column, row, mouse.group(4) == b"M",
                         bool(code & MOTION)), used
        params, final = body[:-1], body[-1:]
        name = _CSI_KEYS.get(body)
        if name is None and final in b"ABCDHF" and _MODIFIERS.fullmatch(params):
            name = _CSI_KEYS[final]  # an arrow with Shift/Ctrl/Alt: ESC [ 1 ; 5 A
        return self._known(Key(name) if name else None), used

    def _known(self, event: InputEvent | None) -> InputEvent | None:
        if event is None:
            self.unknown += 1
        return event


@contextlib.contextmanager
def terminal_input(fd: int, on_bytes: Callable[[bytes], None], mouse: bool = True,
                   out_fd: int | None = None) -> Iterator[None]:
    """Cbreak mode (keys one by one, no echo) and mouse reporting on ``fd`` while the body
    runs; the running event loop hands every read to ``on_bytes``. The saved terminal
    settings come back and mouse reporting goes off on the way out, however it is left."""
    out = fd if out_fd is None else out_fd
    saved = termios.tcgetattr(fd)
    loop = asyncio.get_running_loop()
    try:
        tty.setcbreak(fd)
        if mouse:
            os.write(out, MOUSE_ON)
        loop.add_reader(fd, lambda: on_bytes(os.read(fd, 256)))
        yield
    finally:
        loop.remove_reader(fd)
        if mouse:
            with contextlib.suppress(OSError):  # a closed terminal has nothing to reset
                os.write(out, MOUSE_OFF)
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


class KeyReader:
    """The terminal's bytes, parsed, to one consumer's ``on_event`` (its key map).

    :meth:`feed` takes bytes (the terminal's reads, or a test's), so a reader can be driven
    without a terminal; :meth:`attached` reads stdin for a ``with`` body.
    """

    def __init__(self, on_event: Callable[[InputEvent], None]) -> None:
        self.parser = TerminalParser()
        self.on_event = on_event

    def feed(self, data: bytes) -> None:
        for event in self.parser.feed(data):
            self.on_event(event)

    def attached(self, fd: int | None = None,
                 mouse: bool = False) -> contextlib.AbstractContextManager[None]:
        """Read the terminal on ``fd`` (stdin by default) while the ``with`` body runs."""
        return terminal_input(sys.stdin.fileno() if fd is None else fd, self.feed, mouse)

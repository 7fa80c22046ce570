"""Ctrl-C and SIGTERM as a request to stop, so a client command ends as ``--duration`` does.

Without this, SIGINT becomes ``KeyboardInterrupt`` inside the event loop: the main task is
cancelled and the command ends without its summary line. Here the first signal sets an
event the command's loop watches; the handlers are then removed, so a second Ctrl-C
interrupts a command that does not stop at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
from collections.abc import Iterator

SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def stop_on_signals() -> Iterator[asyncio.Event]:
    """An event set by the first SIGINT/SIGTERM while the block runs (on the running loop).

    Off the main thread (signal handlers cannot be installed there) the event is simply
    never set by a signal.
    """
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    installed: list[signal.Signals] = []

    def stopping() -> None:
        stop.set()
        while installed:
            loop.remove_signal_handler(installed.pop())

    for signum in SIGNALS:
        try:
            loop.add_signal_handler(signum, stopping)
        except (ValueError, RuntimeError):  # not the main thread
            break
        installed.append(signum)
    try:
        yield stop
    finally:
        while installed:
            loop.remove_signal_handler(installed.pop())

"""Which of the demo's clients the server admitted, read from the server's own log.

The server logs ``client_joined … name='NAME'`` once per admitted session (its status
report carries counts only), and every demo client joins under its process name, so the
log says by name who is connected and who never was. The demo's ``--duration`` counts
from the moment all of them are; a client that exits first, or a join phase longer than
the time-out, ends the wait with the missing names.
"""

from __future__ import annotations

import enum
import re
from collections.abc import Sequence
from pathlib import Path

from dve.client.demo.processes import ChildProcess

_JOINED = re.compile(r" client_joined .*?\bname='([^'\n]*)'")


def log_size(path: Path) -> int:
    """Where this run's lines will start in an appended log."""
    try:
        return path.stat().st_size
    except OSError:
        return 0


class JoinPhase(enum.Enum):
    WAITING = "waiting"
    CONNECTED = "connected"  # every client joined
    FAILED = "failed"  # the time-out passed, or a client exited before it joined


class JoinWatch:
    """Follows the server's log (only the lines written since the last look); ``offset``
    skips what an earlier run in the same folder left there (the logs are appended to)."""

    def __init__(self, server_log: Path, clients: Sequence[ChildProcess], timeout: float,
                 started: float, offset: int = 0) -> None:
        self.server_log = server_log
        self.clients = [c for c in clients if c.joins]
        self.timeout = timeout
        self.started = started
        self.joined: set[str] = set()
        self._offset = offset

    def _read(self) -> None:
        try:
            with self.server_log.open("rb") as log:
                log.seek(self._offset)
                data = log.read()
        except OSError:
            return
        whole = data[:data.rfind(b"\n") + 1]  # a line still being written waits
        self._offset += len(whole)
        self.joined.update(_JOINED.findall(whole.decode("utf-8", "replace")))

    @property
    def missing(self) -> list[str]:
        """The clients not (yet) admitted, in start order."""
        return [c.name for c in self.clients if c.name not in self.joined]

    def check(self, now: float) -> JoinPhase:
        self._read()
        missing = set(self.missing)
        if not missing:
            return JoinPhase.CONNECTED
        gone = any(not c.running for c in self.clients if c.name in missing)
        if gone or now - self.started > self.timeout:
            return JoinPhase.FAILED
        return JoinPhase.WAITING

"""Does multicast reach this client? The rule of docs/SESSION_PROTOCOL.md ("Multicast or relay").

A network that drops multicast (no multicast routing between server and client, an
interface without multicast) looks from the client like a quiet world, so silence alone
proves nothing. The probe waits for traffic only while some is due: the control channel
works (a heartbeat echo came back) and something is in view, whose Entity State the server
multicasts at least once per DIS heartbeat (5 s) even at rest. Sans-I/O: time is an argument.
"""

from __future__ import annotations

#: Seconds of silence that prove multicast missing: the server's Entity State heartbeat
#: (DIS's 5 s) and a second for scheduling and the join itself.
DEFAULT_WINDOW = 6.0


class MulticastProbe:
    """One verdict per session: multicast heard, or overdue for ``window`` seconds."""

    def __init__(self, window: float = DEFAULT_WINDOW) -> None:
        if not window > 0.0:
            raise ValueError(f"multicast probe window must be positive, got {window!r}")
        self.window = window
        self.deadline: float | None = None
        self.heard = False

    def start(self, now: float) -> None:
        """The groups are joined: traffic may come from now on."""
        self.deadline = now + self.window
        self.heard = False

    def stop(self) -> None:
        """No probe (relay mode, or the session is gone)."""
        self.deadline = None

    @property
    def pending(self) -> bool:
        """Started and no verdict yet: the caller should keep asking :meth:`overdue`."""
        return self.deadline is not None and not self.heard

    def hear(self) -> None:
        """A valid datagram arrived on a multicast group: multicast works."""
        self.heard = True

    def overdue(self, now: float, due: bool) -> bool:
        """True once, when ``window`` seconds of due traffic passed with nothing heard.

        While nothing is due (no heartbeat echo yet, nothing in view) the window restarts,
        so it always measures silence that the server's heartbeats would have broken.
        """
        if not self.pending:
            return False
        if not due:
            self.deadline = max(self.deadline, now + self.window)
            return False
        if now < self.deadline:
            return False
        self.deadline = None
        return True

"""Counted, rate-limited rejects on the clients' receive paths.

Every receive path (group and control sockets, the recorder, the replayer's control port,
the viewer's page socket) turns whatever one datagram or command raises into one reject:
a counter by reason and at most one log line per reason every few seconds, never a crash.
A single crafted datagram used to take every client down with a traceback (issue #24).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from dve.client.logs import client_logger
from dve.protocol.logs import EventLog, RateLimitedLog


class Rejects:
    """Reject counts by reason (``counts``, shared with whoever reports them) and a
    rate-limited warning per reason on the ``dve.client`` logger."""

    def __init__(self, counts: Counter[str] | None = None, *,
                 log: RateLimitedLog | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.counts: Counter[str] = Counter() if counts is None else counts
        self.log = log if log is not None else RateLimitedLog(EventLog(client_logger()))
        self.clock = clock

    def reject(self, reason: str, count: int = 1, **fields: Any) -> None:
        """Count ``count`` rejects and log them (at most once per reason per interval)."""
        self.counts[reason] += count
        if count != 1:
            fields["count"] = count
        self.log.warning(f"rejected_{reason}", self.clock(), **fields)

    def unexpected(self, exc: BaseException, **fields: Any) -> str:
        """Count an exception no check anticipated as ``unexpected_<type>``; the log names
        the type only (the message of an exception about hostile input may hold that input
        or be costly to format). Returns the reason."""
        reason = f"unexpected_{type(exc).__name__}"
        self.reject(reason, error=type(exc).__name__, **fields)
        return reason

    @property
    def total(self) -> int:
        return sum(self.counts.values())

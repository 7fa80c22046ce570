"""Recycled 16-bit ids (DIS entity numbers, client site ids), each reused only after a rest.

DIS ids are 16 bits, so a long-running server must reuse them: without that, churn (joins,
hands, haptic tools) used up all 65,534 entity numbers within minutes and the server
refused everyone from then on. Reuse has one hazard: a receiver that missed the Remove
Entity still shows the old entity until its own time-out (2.4 heartbeats, 12 s by
default), and would take a new entity with the same number for the old one. So an id
given back rests for ``quarantine`` seconds before it is handed out again; an id that is
still resting is never reused, and when no id is free :meth:`IdPool.take` says so (the
caller refuses the request) instead of raising.

Sans-I/O: the caller passes its clock (``now``) to every call; one pool uses one clock.
"""

from __future__ import annotations

from collections import deque


class IdPool:
    """Ids ``first..last``: fresh ones in order, then given-back ones after their rest."""

    def __init__(self, first: int, last: int, quarantine: float) -> None:
        self.first = first
        self.last = last
        self.quarantine = quarantine
        self._next = first
        #: (when it was given back, id), oldest first
        self._resting: deque[tuple[float, int]] = deque()

    def _rested(self, now: float) -> bool:
        return bool(self._resting) and now - self._resting[0][0] >= self.quarantine

    def can_take(self, now: float) -> bool:
        """Whether :meth:`take` would give an id now."""
        return self._rested(now) or self._next <= self.last

    def take(self, now: float) -> int | None:
        """An id nobody holds and nobody gave back within the quarantine; None if none is."""
        if self._rested(now):
            return self._resting.popleft()[1]
        if self._next > self.last:
            return None
        taken = self._next
        self._next += 1
        return taken

    def give_back(self, value: int, now: float) -> None:
        """``value`` is free again; it rests from ``now`` before it is reused."""
        self._resting.append((now, value))

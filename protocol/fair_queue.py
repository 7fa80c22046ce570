"""The control port's inbox, fair between senders: one bounded queue per source address,
drained round-robin, so one sender's flood delays only itself.

A single FIFO let a session flooding 20,000 intents a second push every other client's
heartbeat behind thousands of its datagrams (round trips up to 0.9 s). Here each source
gets one datagram per round, however much it sent, and at most ``turns`` per drain
(:meth:`FairQueue.new_drain`): the rest waits for the next drain, so a flood costs the
tick a few handled datagrams, not its whole inbound share. Everything is bounded:
datagrams per source, datagrams in all, and sources. When the whole inbox is full the
datagram dropped is the oldest of the longest queue (the heaviest sender pays), and every
drop is counted by reason and by source.

Sans-I/O and O(1) per datagram (the heaviest queue is tracked as datagrams arrive; a scan
runs only when that guess went stale), since it runs in the socket's callback.
"""

from __future__ import annotations

import collections

from dve.protocol.address import Address

#: Drop reasons (``drops`` keys).
SOURCE_FULL = "source_full"  # the sender's own queue was full: its oldest went
INBOX_FULL = "inbox_full"  # the whole inbox was full: the heaviest sender's oldest went
TOO_MANY_SOURCES = "too_many_sources"  # a new sender while ``max_sources`` were queued


class FairQueue:
    """Datagrams by source, ``popleft`` round-robin over the sources with something queued.

    The interface of the deque it replaces (``append``, ``popleft``, ``len``), so every
    reader of the control port keeps working unchanged.
    """

    def __init__(self, limit: int, per_source: int, max_sources: int) -> None:
        self.limit = limit
        self.per_source = per_source
        self.max_sources = max_sources
        self._queues: dict[Address, collections.deque[bytes]] = {}
        self._turns: collections.deque[Address] = collections.deque()  # round-robin order
        self._parked: list[Address] = []  # used this drain's turns; rejoin at the next
        self._served: dict[Address, int] = {}
        self._quota = 0  # turns per source in this drain; 0 = no limit
        self._count = 0
        self._heaviest: Address | None = None
        self.drops: collections.Counter[str] = collections.Counter()
        #: Drops by source since :meth:`take_drops_by_source` (at most ``max_sources`` kept).
        self.drops_by_source: collections.Counter[Address] = collections.Counter()

    def __len__(self) -> int:
        return self._count

    def __bool__(self) -> bool:
        return self._count > 0

    @property
    def ready(self) -> bool:
        """Whether :meth:`popleft` has a datagram for this drain."""
        return bool(self._turns)

    @property
    def sources(self) -> int:
        """Senders with at least one datagram queued."""
        return len(self._queues)

    @property
    def dropped(self) -> int:
        return self.drops.total()

    def append(self, item: tuple[bytes, Address]) -> None:
        data, source = item
        queue = self._queues.get(source)
        if queue is not None and len(queue) >= self.per_source:
            queue.popleft()
            self._count -= 1
            self._drop(SOURCE_FULL, source)
        elif self._count >= self.limit:
            self._evict()
            queue = self._queues.get(source)  # gone if it was the longest, with one left
        if queue is None:
            if len(self._queues) >= self.max_sources:
                self._drop(TOO_MANY_SOURCES, source)
                return
            queue = self._queues[source] = collections.deque()
            self._turns.append(source)
        queue.append(data)
        self._count += 1
        heaviest = self._queues.get(self._heaviest) if self._heaviest is not None else None
        if heaviest is None or len(queue) > len(heaviest):
            self._heaviest = source

    def new_drain(self, turns: int) -> None:
        """From now on each source gets at most ``turns`` datagrams out of :meth:`popleft`
        until the next call (0: no limit); sources parked in the last drain go last."""
        self._turns.extend(self._parked)
        self._parked.clear()
        self._served.clear()
        self._quota = turns

    def popleft(self) -> tuple[bytes, Address]:
        """The oldest datagram of the source whose turn it is (IndexError when none is
        :attr:`ready`)."""
        source = self._turns.popleft()
        queue = self._queues[source]
        data = queue.popleft()
        self._count -= 1
        if not queue:
            del self._queues[source]
        elif not self._quota:
            self._turns.append(source)
        else:
            served = self._served[source] = self._served.get(source, 0) + 1
            (self._parked if served >= self._quota else self._turns).append(source)
        return data, source

    def take_drops_by_source(self) -> collections.Counter[Address]:
        """The drops by source since the last call (for a log line naming the flooders)."""
        taken, self.drops_by_source = self.drops_by_source, collections.Counter()
        return taken

    def _drop(self, reason: str, source: Address) -> None:
        self.drops[reason] += 1
        if source in self.drops_by_source or len(self.drops_by_source) < self.max_sources:
            self.drops_by_source[source] += 1

    def _evict(self) -> None:
        """Make room for one: the oldest datagram of the longest queue goes."""
        fair = self._count // max(1, len(self._queues))
        source = self._heaviest
        queue = self._queues.get(source) if source is not None else None
        if queue is None or len(queue) < fair:  # the guess went stale: look
            source, queue = max(self._queues.items(), key=lambda kv: len(kv[1]))
            self._heaviest = source
        queue.popleft()
        self._count -= 1
        self._drop(INBOX_FULL, source)
        if not queue:
            del self._queues[source]
            (self._parked if source in self._parked else self._turns).remove(source)

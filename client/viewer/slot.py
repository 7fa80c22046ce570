"""One page's delivery slot: the latest frame only, handed out when the page asks.

A page acknowledges each frame it has drawn; only then does it get the next one. Frames
that arrive while it is still drawing replace the one waiting, so a slow page (a busy
laptop, a background tab) skips frames instead of queueing them: memory per page stays one
frame whatever the frame rate, and what it shows is never older than one frame.
"""

from __future__ import annotations

import asyncio
from typing import Generic, TypeVar

Item = TypeVar("Item")


class SlotClosed(Exception):
    """The page went away while its sender waited for a frame."""


class LatestFrameSlot(Generic[Item]):
    """Holds at most one undelivered item; ``credit_limit`` frames may be in flight."""

    def __init__(self, credit_limit: int = 1) -> None:
        if credit_limit < 1:
            raise ValueError(f"credit_limit must be at least 1, got {credit_limit}")
        self.credit_limit = credit_limit
        self._item: Item | None = None
        self._credits = credit_limit  # a fresh page may take its first frame unasked
        self._wake = asyncio.Event()
        self.closed = False
        self.offered = 0
        self.delivered = 0
        self.dropped = 0  # items replaced before the page asked for them

    @property
    def ready(self) -> bool:
        """The page has asked for a frame and none is waiting for it."""
        return self._credits > 0 and self._item is None and not self.closed

    def put(self, item: Item) -> None:
        """Offer the newest item; an undelivered older one is dropped."""
        if self._item is not None:
            self.dropped += 1
        self._item = item
        self.offered += 1
        self._wake.set()

    def ack(self) -> None:
        """The page drew a frame and asks for the next (credits never exceed the limit)."""
        self._credits = min(self._credits + 1, self.credit_limit)
        self._wake.set()

    def close(self) -> None:
        self.closed = True
        self._wake.set()

    async def take(self) -> Item:
        """Wait until an item is waiting and the page has credit; raises SlotClosed."""
        while True:
            if self.closed:
                raise SlotClosed("the page has gone")
            if self._item is not None and self._credits > 0:
                item, self._item = self._item, None
                self._credits -= 1
                self.delivered += 1
                return item
            self._wake.clear()
            await self._wake.wait()

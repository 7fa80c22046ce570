"""Answering a Nack, once for every sender of sequenced events (the server's event
channels, the replayer's stand-in server, test fakes).

A Nack is tiny and its answer is not, so answers are budgeted in bytes (the caller's token
buckets): overlapping ranges are merged first (each kept event is resent at most once per
Nack), at most :data:`MAX_RESEND_PER_NACK` events go out per answer and what does not fit
now is left for the receiver's next Nack, and a gap that could never fit in one burst, or
that reaches below what the sender still keeps, is refused with Gone, which makes the
receiver re-sync from the snapshot instead.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Protocol

from dve.protocol.extension import GonePdu

#: Events one answer may resend (bounds the work of one Nack whatever the budget).
MAX_RESEND_PER_NACK = 512


class EventWindow(Protocol):
    """The sender's kept events of one channel: ``first_available..last_sequence``."""

    @property
    def first_available(self) -> int: ...

    @property
    def last_sequence(self) -> int: ...

    def kept(self, sequence: int) -> bytes | None:
        """The datagram that carried ``sequence`` (in the window), None for a hole."""

    def size(self, low: int, high: int) -> int:
        """Bytes of the kept datagrams ``low..high`` (inclusive, inside the window)."""


class MappedWindow:
    """An :class:`EventWindow` over a map sequence -> datagram that may have holes (a
    replay's kept events, a test fake's history)."""

    def __init__(self, events: Mapping[int, bytes], first_available: int,
                 last_sequence: int) -> None:
        self.events = events
        self.first_available = first_available
        self.last_sequence = last_sequence

    def kept(self, sequence: int) -> bytes | None:
        return self.events.get(sequence)

    def size(self, low: int, high: int) -> int:
        return sum(len(self.events.get(s, b"")) for s in range(low, high + 1))


@dataclass(frozen=True)
class NackAnswer:
    """What to unicast back: the kept datagrams and, if nothing more will be resent, a Gone.

    ``deferred`` counts the distinct kept events asked for but left out for lack of budget
    (the receiver asks again); ``refused`` is set when the gap was too large for the budget
    and Gone tells the receiver to re-sync instead.
    """

    datagrams: list[bytes]
    gone: GonePdu | None
    deferred: int = 0
    refused: bool = False


def merged_ranges(ranges: Iterable[tuple[int, int]], low: int, high: int
                  ) -> list[tuple[int, int]]:
    """The inclusive ``ranges`` clamped to ``low..high``, sorted and merged where they
    overlap or touch, so that every sequence appears at most once."""
    clamped = sorted((max(low, int(a)), min(high, int(b))) for a, b in ranges)
    out: list[tuple[int, int]] = []
    for a, b in clamped:
        if a > b:
            continue
        if out and a <= out[-1][1] + 1:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


def answer_nack(window: EventWindow, channel: int, ranges: Iterable[tuple[int, int]],
                budget: float = float("inf"), burst: float = float("inf")) -> NackAnswer:
    """Resend the kept events of the inclusive ``ranges``, each once, oldest first, as many
    as ``budget`` bytes and :data:`MAX_RESEND_PER_NACK` allow; Gone when any is older than
    the window, when all of them together exceed ``burst`` (they could never be resent at
    once), or beside the resent ones when the window has a hole where one was asked for."""
    first, last = window.first_available, window.last_sequence
    wanted = merged_ranges(ranges, 1, last)
    if not wanted:
        return NackAnswer([], None)
    if wanted[0][0] < first:  # the receiver re-syncs from a snapshot anyway
        return NackAnswer([], GonePdu(channel=channel, first_available=first))
    if burst != float("inf") and sum(window.size(a, b) for a, b in wanted) > burst:
        return NackAnswer([], GonePdu(channel=channel, first_available=wanted[-1][1] + 1),
                          refused=True)
    datagrams: list[bytes] = []
    spent, holes = 0, 0
    total = sum(b - a + 1 for a, b in wanted)
    for a, b in wanted:
        for sequence in range(a, b + 1):
            datagram = window.kept(sequence)
            if datagram is None:
                holes += 1
                continue
            if spent + len(datagram) > budget or len(datagrams) >= MAX_RESEND_PER_NACK:
                return NackAnswer(datagrams, None, deferred=total - holes - len(datagrams))
            datagrams.append(datagram)
            spent += len(datagram)
    gone = GonePdu(channel=channel, first_available=first) if holes else None
    return NackAnswer(datagrams, gone)

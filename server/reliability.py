"""Event sequencing and recovery (the seed's DWTP daemons, §10.2.5).

Every event PDU travels in one datagram followed by an EventSequence PDU carrying its channel
and sequence number (:mod:`dve.protocol.event_datagram`, docs/SESSION_PROTOCOL.md): the
standard PDU first, so Wireshark and one-PDU-per-datagram DIS receivers see it. The channel
keeps the last ``window`` datagrams, so a Nack can be answered with the very bytes that were
multicast, or with Gone for what has fallen out of the window.

A Nack is tiny and its answer is not, so answers are budgeted in bytes (the caller's token
buckets): overlapping ranges are merged first (each kept event is resent at most once per
Nack), what does not fit in the budget now is left for the receiver's next Nack, and a gap
that could never fit in one burst is refused with Gone, which makes the receiver re-sync
from the snapshot instead.
"""

from __future__ import annotations

import collections
from collections.abc import Iterable
from dataclasses import dataclass

from dve.protocol.codec import AnyPdu
from dve.protocol.event_datagram import event_datagram
from dve.protocol.extension import EventSequencePdu, GonePdu
from dve.protocol.header import PduHeader

SESSION_CHANNEL = 0
#: Events one answer may resend (bounds the work of one Nack whatever the budget).
MAX_RESEND_PER_NACK = 512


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


class EventChannel:
    """One sequenced event stream with a bounded recovery window."""

    def __init__(self, channel: int, window: int, exercise: int, first_sequence: int = 1) -> None:
        self.channel = channel
        self.window = window
        self.exercise = exercise
        self.next_sequence = first_sequence
        self._kept: collections.deque[bytes] = collections.deque(maxlen=window)
        #: Bytes emitted before each kept datagram, so a range's size is one subtraction.
        self._offset: collections.deque[int] = collections.deque(maxlen=window)
        self._emitted = 0

    @property
    def last_sequence(self) -> int:
        """The sequence of the newest event (0 before the first)."""
        return self.next_sequence - 1

    @property
    def first_available(self) -> int:
        return self.next_sequence - len(self._kept)

    def emit(self, pdu: AnyPdu) -> bytes:
        """Number an event PDU and return the datagram that carries it."""
        sequence = self.next_sequence
        self.next_sequence += 1
        tag = EventSequencePdu(header=PduHeader(exercise_id=self.exercise,
                                                timestamp=pdu.header.timestamp),
                               channel=self.channel, sequence=sequence)
        datagram = event_datagram(pdu.encode(), tag)
        self._kept.append(datagram)
        self._offset.append(self._emitted)
        self._emitted += len(datagram)
        return datagram

    def _size(self, low: int, high: int, first: int) -> int:
        """Bytes of the kept datagrams ``low..high`` (inclusive, all kept)."""
        end = self._emitted if high == self.last_sequence else self._offset[high + 1 - first]
        return end - self._offset[low - first]

    def answer(self, ranges: Iterable[tuple[int, int]], budget: float = float("inf"),
               burst: float = float("inf")) -> NackAnswer:
        """Resend the kept events of the inclusive ``ranges``, each once, oldest first, as
        many as ``budget`` bytes allow; Gone when any is older than the window, or when
        all of them together exceed ``burst`` (they could never be resent at once)."""
        first, last = self.first_available, self.last_sequence
        wanted = merged_ranges(ranges, 1, last)
        if not wanted:
            return NackAnswer([], None)
        if wanted[0][0] < first:  # the receiver re-syncs from a snapshot anyway
            return NackAnswer([], GonePdu(channel=self.channel, first_available=first))
        if sum(self._size(a, b, first) for a, b in wanted) > burst:
            return NackAnswer([], GonePdu(channel=self.channel,
                                          first_available=wanted[-1][1] + 1), refused=True)
        datagrams: list[bytes] = []
        spent = 0
        total = sum(b - a + 1 for a, b in wanted)
        for a, b in wanted:
            for sequence in range(a, b + 1):
                datagram = self._kept[sequence - first]
                if spent + len(datagram) > budget or len(datagrams) >= MAX_RESEND_PER_NACK:
                    return NackAnswer(datagrams, None, deferred=total - len(datagrams))
                datagrams.append(datagram)
                spent += len(datagram)
        return NackAnswer(datagrams, None)

"""Event sequencing and recovery (the seed's DWTP daemons, §10.2.5).

Every event PDU travels in one datagram behind an EventSequence PDU carrying its channel and
sequence number (docs/SESSION_PROTOCOL.md). The channel keeps the last ``window`` datagrams,
so a Nack can be answered with the very bytes that were multicast, or with Gone for what
has fallen out of the window.
"""

from __future__ import annotations

import collections
from collections.abc import Iterable
from dataclasses import dataclass

from dve.protocol.codec import AnyPdu
from dve.protocol.extension import EventSequencePdu, GonePdu
from dve.protocol.header import PduHeader

SESSION_CHANNEL = 0
#: Ranges a single Nack may ask for, and events one answer may resend (bounds the work a
#: forged Nack can cause).
MAX_RESEND_PER_NACK = 512


@dataclass(frozen=True)
class NackAnswer:
    """What to unicast back: the kept datagrams and, if anything was too old, a Gone."""

    datagrams: list[bytes]
    gone: GonePdu | None


class EventChannel:
    """One sequenced event stream with a bounded recovery window."""

    def __init__(self, channel: int, window: int, exercise: int, first_sequence: int = 1) -> None:
        self.channel = channel
        self.window = window
        self.exercise = exercise
        self.next_sequence = first_sequence
        self._kept: collections.deque[bytes] = collections.deque(maxlen=window)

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
        header = EventSequencePdu(header=PduHeader(exercise_id=self.exercise),
                                  channel=self.channel, sequence=sequence)
        datagram = header.encode() + pdu.encode()
        self._kept.append(datagram)
        return datagram

    def answer(self, ranges: Iterable[tuple[int, int]]) -> NackAnswer:
        """Resend what is kept of the inclusive ``ranges``; Gone for anything older."""
        first = self.first_available
        datagrams: list[bytes] = []
        too_old = False
        for low, high in ranges:
            low, high = max(1, int(low)), min(int(high), self.last_sequence)
            if low < first:
                too_old = True
                low = first
            for sequence in range(low, high + 1):
                if len(datagrams) >= MAX_RESEND_PER_NACK:
                    break
                datagrams.append(self._kept[sequence - first])
        gone = GonePdu(channel=self.channel, first_available=first) if too_old else None
        return NackAnswer(datagrams, gone)

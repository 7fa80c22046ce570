"""Event sequencing and recovery (the seed's DWTP daemons, §10.2.5).

Every event PDU travels in one datagram followed by an EventSequence PDU carrying its channel
and sequence number (:mod:`dve.protocol.event_datagram`, docs/SESSION_PROTOCOL.md): the
standard PDU first, so Wireshark and one-PDU-per-datagram DIS receivers see it. The channel
keeps the last ``window`` datagrams, so a Nack can be answered with the very bytes that were
multicast, or with Gone for what has fallen out of the window.

How a Nack is answered (merged ranges, byte budget, one cap, Gone) is the session
protocol's :func:`dve.protocol.session.nack.answer_nack`, the same for the replayer;
the channel is its :class:`~dve.protocol.session.nack.EventWindow`.
"""

from __future__ import annotations

import collections
from collections.abc import Iterable

from dve.protocol.codec import AnyPdu
from dve.protocol.event_datagram import event_datagram
from dve.protocol.extension import EventSequencePdu
from dve.protocol.header import PduHeader
from dve.protocol.session.nack import MAX_RESEND_PER_NACK as MAX_RESEND_PER_NACK
from dve.protocol.session.nack import NackAnswer, answer_nack
from dve.protocol.session.nack import merged_ranges as merged_ranges

SESSION_CHANNEL = 0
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

    def kept(self, sequence: int) -> bytes:
        """The datagram of ``sequence`` (inside the window: it has no holes)."""
        return self._kept[sequence - self.first_available]

    def size(self, low: int, high: int) -> int:
        """Bytes of the kept datagrams ``low..high`` (inclusive, all kept): one subtraction."""
        first = self.first_available
        end = self._emitted if high == self.last_sequence else self._offset[high + 1 - first]
        return end - self._offset[low - first]

    def answer(self, ranges: Iterable[tuple[int, int]], budget: float = float("inf"),
               burst: float = float("inf")) -> NackAnswer:
        """The answer to a Nack of the inclusive ``ranges`` (:func:`answer_nack`)."""
        return answer_nack(self, self.channel, ranges, budget, burst)

"""What the server sends: one batch of datagrams (:class:`Outbox`) and the queue that collects
the answers of the control port and the events between two ticks (:class:`Mailbox`).

Sans-I/O: nothing here touches a socket; the tick loop sends an :class:`Outbox` as it is.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

from dve.protocol.codec import AnyPdu
from dve.protocol.header import with_timestamp
from dve.protocol.transport import Address


@dataclass
class Outbox:
    """Datagrams to send: per multicast group, per unicast address, events."""

    multicast: list[tuple[Address, list[bytes], int]] = field(default_factory=list)
    unicast: list[tuple[Address, list[bytes]]] = field(default_factory=list)
    events: list[bytes] = field(default_factory=list)
    #: PDUs queued outside ``multicast`` by type (events, replies, relayed), for the metrics
    kinds: collections.Counter[str] = field(default_factory=collections.Counter)

    def relay(self, address: Address, datagrams: list[bytes], pdus: int) -> None:
        """Entity State bundles (``pdus`` ESPDUs in all) by unicast to a relayed client."""
        if datagrams:
            self.unicast.append((address, datagrams))
            self.kinds["EntityStatePdu"] += pdus


class Mailbox:
    """Replies and events queued between two ticks (the control port's answers, the
    sessions' and the tick's events); the tick takes them all at once (:meth:`take`)."""

    def __init__(self, timestamp: int = 0) -> None:
        self._outbox = Outbox()
        #: The DIS timestamp given to replies built without one (the extension PDUs)
        self.timestamp = timestamp

    def reply(self, address: Address, *pdus: AnyPdu) -> None:
        """One datagram of ``pdus`` to ``address`` (stamped with :attr:`timestamp`)."""
        self._outbox.unicast.append((address, [b"".join(self._stamped(p) for p in pdus)]))
        self._outbox.kinds.update(type(p).__name__ for p in pdus)

    def _stamped(self, pdu: AnyPdu) -> bytes:
        encoded = pdu.encode()
        return encoded if pdu.header.timestamp else with_timestamp(encoded, self.timestamp)

    def resend(self, address: Address, datagrams: list[bytes]) -> None:
        """Event datagrams sent again by unicast (a Nack's answer)."""
        self._outbox.unicast.append((address, datagrams))
        self._outbox.kinds["resent_event"] += len(datagrams)

    def event(self, datagram: bytes, pdu: AnyPdu) -> None:
        """A sequenced event datagram for the session group."""
        self._outbox.events.append(datagram)
        self._outbox.kinds[type(pdu).__name__] += 1

    def take(self, timestamp: int) -> Outbox:
        """Everything queued; later replies get ``timestamp``."""
        outbox, self._outbox = self._outbox, Outbox()
        self.timestamp = timestamp
        return outbox

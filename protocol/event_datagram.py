"""The layout of a sequenced event datagram (docs/SESSION_PROTOCOL.md, "Event PDUs").

An event datagram is ``[standard PDU][EventSequence]`` (and, sealed with a shared secret,
the group AuthTrailer after both). The standard PDU comes first because Wireshark
dissects only the first PDU of a datagram and many DIS receivers read one PDU per
datagram; both then see the Collision, Create Entity or Stop/Freeze and ignore the
EventSequence (family 150) behind it, which tags the PDU *before* it.

Recordings made before this layout hold ``[EventSequence][standard PDU]``. Readers accept
both, told apart by the first PDU: a datagram in the current layout never starts with an
EventSequence, one in the old layout always does. Sans-I/O: bytes in, indices out.
"""

from __future__ import annotations

from collections.abc import Sequence

from dve.protocol.errors import ProtocolError
from dve.protocol.extension import EXTENSION_FAMILY, EventSequencePdu

_TAG_TYPE = EventSequencePdu.PDU_TYPE


class OrphanSequence(ProtocolError):
    """An EventSequence PDU with no event PDU beside it in its datagram."""

    reason = "orphan_sequence"


def event_datagram(event: bytes, tag: EventSequencePdu) -> bytes:
    """The datagram that carries one encoded event PDU and its sequence tag."""
    return event + tag.encode()


def is_sequence_tag(part: bytes | memoryview) -> bool:
    """Whether one PDU of a datagram (at least a header long) is an EventSequence."""
    return part[2] == _TAG_TYPE and part[3] == EXTENSION_FAMILY


def tagged_events(parts: Sequence[bytes | memoryview]) -> dict[int, int]:
    """Index of each tagged event PDU among ``parts`` -> index of its EventSequence.

    A tag tags the PDU before it, or the one after it when the datagram starts with a tag
    (the old layout). A tag with nothing to tag (at the end, or beside another tag)
    raises :class:`OrphanSequence`.
    """
    tags = [i for i, part in enumerate(parts) if is_sequence_tag(part)]
    if not tags:
        return {}
    step = 1 if tags[0] == 0 else -1
    events: dict[int, int] = {}
    for i in tags:
        event = i + step
        if event >= len(parts) or is_sequence_tag(parts[event]):
            raise OrphanSequence(f"EventSequence at PDU {i} of its datagram tags no event")
        events[event] = i
    return events

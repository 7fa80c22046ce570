"""Turns received datagrams into Entity State batches, sequenced events and other PDUs.

Entity State PDUs (the bulk of the traffic) are collected per datagram and decoded in one
batch-codec call; everything else goes through the scalar codec. An EventSequence PDU
tags the event PDU before it in the same datagram (or after it, in the old layout that
replays of older recordings carry: :mod:`dve.protocol.event_datagram`). A malformed datagram
is dropped whole and counted by the protocol error's reason, never raised to the caller.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field, fields

import numpy as np

from dve.client.rejects import Rejects
from dve.client.remote import batch_from_pdus
from dve.protocol.batch import ESPDU_SIZE, EntityStateBatch, decode_entity_states
from dve.protocol.bundle import unbundle
from dve.protocol.codec import AnyPdu, decode
from dve.protocol.errors import ProtocolError
from dve.protocol.event_datagram import tagged_events
from dve.protocol.extension import EventSequencePdu
from dve.protocol.header import PduType
from dve.protocol.pdus import EntityStatePdu

_ENTITY_STATE = int(PduType.ENTITY_STATE)


@dataclass(frozen=True)
class SequencedEvent:
    """An event PDU with the channel and sequence its EventSequence gave it."""

    channel: int
    sequence: int
    pdu: AnyPdu


@dataclass
class Parsed:
    """What one datagram held."""

    states: EntityStateBatch | None = None
    events: list[SequencedEvent] = field(default_factory=list)
    others: list[AnyPdu] = field(default_factory=list)
    pdus: int = 0


def parse_datagram(datagram: bytes | memoryview) -> Parsed:
    """Split and decode one datagram; any bad part raises its :class:`ProtocolError`."""
    parts = unbundle(datagram)
    parsed = Parsed(pdus=len(parts))
    fixed: list[memoryview] = []
    variable: list[EntityStatePdu] = []
    events = tagged_events(parts)
    tags = set(events.values())
    for i, part in enumerate(parts):
        if i in tags:
            continue
        if part[2] == _ENTITY_STATE and i not in events:
            if len(part) == ESPDU_SIZE:
                fixed.append(part)
            else:
                pdu = decode(part)
                assert isinstance(pdu, EntityStatePdu)
                variable.append(pdu)
            continue
        pdu = decode(part)
        if i in events:
            tag = decode(parts[events[i]])
            assert isinstance(tag, EventSequencePdu)
            parsed.events.append(SequencedEvent(tag.channel, tag.sequence, pdu))
        else:
            parsed.others.append(pdu)
    batches = []
    if fixed:
        batches.append(decode_entity_states(b"".join(fixed)))
    if variable:
        batches.append(batch_from_pdus(variable))
    if batches:
        parsed.states = batches[0] if len(batches) == 1 else concat_batches(batches)
    return parsed


def concat_batches(batches: list[EntityStateBatch]) -> EntityStateBatch:
    """One batch holding the rows of several, in order."""
    return EntityStateBatch(
        **{f.name: np.concatenate([getattr(b, f.name) for b in batches])
           for f in fields(EntityStateBatch)}
    )


class DatagramReader:
    """:func:`parse_datagram` with drop counting: bad input is tallied, never raised.

    A :class:`ProtocolError` is counted by its reason; any other exception (a bug that
    hostile bytes found) as ``unexpected_<type>`` with a rate-limited log line, so one
    datagram can never end the client that reads it.
    """

    def __init__(self, rejects: Rejects | None = None) -> None:
        self.rejects = rejects if rejects is not None else Rejects()
        self.drops: Counter[str] = self.rejects.counts

    def read(self, datagram: bytes | memoryview) -> Parsed | None:
        try:
            return parse_datagram(datagram)
        except ProtocolError as exc:
            self.drops[exc.reason] += 1
        except Exception as exc:  # whatever else it raises: one counted reject
            self.rejects.unexpected(exc, where="datagram")
        return None

    @property
    def dropped(self) -> int:
        return sum(self.drops.values())

"""Encode and decode any PDU dve knows: the one entry point for bytes ↔ records."""

from __future__ import annotations

from collections.abc import Callable

from dve.protocol.bundle import unbundle
from dve.protocol.errors import (
    BadVersion,
    LengthMismatch,
    OversizeMessage,
    TruncatedPdu,
    UnknownPduType,
)
from dve.protocol.extension import EXTENSION_FAMILY, EXTENSION_PDUS, ExtensionPdu
from dve.protocol.header import HEADER_SIZE, MAX_PDU_SIZE, READABLE_TEXT, READABLE_VERSIONS, PduType
from dve.protocol.pdu_base import Pdu, make_fast_decoder
from dve.protocol.pdus import STANDARD_PDUS

AnyPdu = Pdu | ExtensionPdu


def pdu_class(pdu_type: int, protocol_family: int) -> type[AnyPdu]:
    """The record class for a header's type and family, or :class:`UnknownPduType`."""
    cls = STANDARD_PDUS.get(pdu_type)
    if cls is not None:
        return cls
    if protocol_family == EXTENSION_FAMILY:
        ext = EXTENSION_PDUS.get(pdu_type)
        if ext is not None:
            return ext
    raise UnknownPduType(f"PDU type {pdu_type} in protocol family {protocol_family}")


def _decode_checked(data: bytes | memoryview) -> AnyPdu:
    """Decode one PDU through every check in order, naming the first thing wrong."""
    n = len(data)
    if (
        n < HEADER_SIZE
        or n > MAX_PDU_SIZE
        or data[0] not in READABLE_VERSIONS
        or ((data[8] << 8) | data[9]) != n
    ):
        _raise_header_error(data)
    return pdu_class(data[2], data[3]).decode_body(data)


#: One-call decoders by PDU type for the hot path (standard types need no family check).
#: Entity State is not among them: ``decode`` itself is its fast path, and what that
#: refuses (variable parameters, a malformed PDU) goes straight to the checked path.
_DECODERS = {pdu_type: make_fast_decoder(cls, _decode_checked)
             for pdu_type, cls in STANDARD_PDUS.items() if pdu_type != PduType.ENTITY_STATE}


def _decode_dispatched(data: bytes | memoryview) -> AnyPdu:
    try:
        decoder = _DECODERS[data[2]]
    except (IndexError, KeyError):
        return _decode_checked(data)
    return decoder(data)


#: Decode exactly one PDU; any malformation raises a :class:`ProtocolError` subclass.
#: A plain Entity State (nearly all of the traffic) is decoded in this one call; any
#: other PDU is dispatched by type.
decode: Callable[[bytes | memoryview], AnyPdu] = make_fast_decoder(
    STANDARD_PDUS[PduType.ENTITY_STATE], _decode_dispatched)


def _raise_header_error(data: bytes | memoryview) -> None:
    """The specific error for a header that failed the hot path's combined check."""
    n = len(data)
    if n < HEADER_SIZE:
        raise TruncatedPdu(f"{n} bytes is shorter than the {HEADER_SIZE}-byte PDU header")
    if n > MAX_PDU_SIZE:
        raise OversizeMessage(f"{n} bytes above the DIS maximum {MAX_PDU_SIZE}")
    if data[0] not in READABLE_VERSIONS:
        raise BadVersion(f"protocol version {data[0]} ({READABLE_TEXT})")
    length = (data[8] << 8) | data[9]
    if length > n:
        raise TruncatedPdu(f"header says {length} bytes, only {n} present")
    raise LengthMismatch(f"header says {length} bytes, PDU has {n}")


def encode(pdu: AnyPdu) -> bytes:
    """The wire bytes of one PDU record (its length field was filled when it was made)."""
    return pdu.encode()


def decode_datagram(datagram: bytes | memoryview) -> list[AnyPdu]:
    """Unbundle and decode a whole datagram; the first bad part rejects it."""
    return [decode(part) for part in unbundle(datagram)]

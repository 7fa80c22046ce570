"""Encode and decode any PDU dve knows: the one entry point for bytes ↔ records."""

from __future__ import annotations

from .bundle import unbundle
from .errors import BadVersion, LengthMismatch, OversizeMessage, TruncatedPdu, UnknownPduType
from .extension import EXTENSION_FAMILY, EXTENSION_PDUS, ExtensionPdu
from .header import HEADER_SIZE, MAX_PDU_SIZE, READABLE_VERSIONS
from .pdu import Pdu
from .pdus import STANDARD_PDUS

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


#: Decoders by PDU type for the hot path (standard types need no family check).
_DECODERS = {pdu_type: cls.decode_body for pdu_type, cls in STANDARD_PDUS.items()}


def decode(data: bytes | memoryview) -> AnyPdu:
    """Decode exactly one PDU; any malformation raises a :class:`ProtocolError` subclass."""
    n = len(data)
    if (
        n < HEADER_SIZE
        or n > MAX_PDU_SIZE
        or data[0] not in READABLE_VERSIONS
        or ((data[8] << 8) | data[9]) != n
    ):
        _raise_header_error(data)
    decoder = _DECODERS.get(data[2])
    if decoder is None:
        decoder = pdu_class(data[2], data[3]).decode_body
    return decoder(data)


def _raise_header_error(data: bytes | memoryview) -> None:
    """The specific error for a header that failed the hot path's combined check."""
    n = len(data)
    if n < HEADER_SIZE:
        raise TruncatedPdu(f"{n} bytes is shorter than the {HEADER_SIZE}-byte PDU header")
    if n > MAX_PDU_SIZE:
        raise OversizeMessage(f"{n} bytes above the DIS maximum {MAX_PDU_SIZE}")
    if data[0] not in READABLE_VERSIONS:
        raise BadVersion(f"protocol version {data[0]} (reads 6 and 7)")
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

"""Lenient reading of other software's captures: decode what is there, name what was forgiven.

Only the capture tools opt in (``dve pdu decode``, ``dve inspect``, ``dve export`` and
``dve replay``), by calling :func:`read_datagram` with a :class:`Leniency`. Every live path
(the server's inbound traffic, the clients) keeps the strict codec, which rejects each of
these cases. What a lenient read forgives, each counted under its name:

``trailing_bytes``
    Bytes after a datagram's last PDU that cannot start one (fewer than a header, or
    neither a header of a DIS version read nor one whose Length field fits) are dropped.
``length_mismatch``
    A PDU whose Length field disagrees with the datagram, but whose own layout (the fixed
    part and the counts it carries) decodes completely from the bytes there, is read at
    its layout's size with the Length field corrected.
``unpadded_datum``
    A PDU that ends right after the value of its last Variable Datum or its Signal data,
    without the padding (:class:`~.errors.UnpaddedDatum`), is read with the missing zero
    bytes appended. Datums and Signal data follow this one rule; a datum that lacks its
    padding anywhere but at the end of the PDU is still rejected.

A PDU of a type dve does not implement is no rejection either: it comes back as an
:class:`UnknownPdu` (its header decoded, its body as received), shown as "unknown type N".
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from dve.protocol.codec import AnyPdu, decode, pdu_class
from dve.protocol.errors import (
    BadBundle,
    LengthMismatch,
    OversizeMessage,
    ProtocolError,
    TruncatedPdu,
    UnknownPduType,
    UnpaddedDatum,
)
from dve.protocol.header import HEADER, HEADER_SIZE, MAX_PDU_SIZE, READABLE_VERSIONS, PduHeader
from dve.protocol.pdu_base import Pdu

TRAILING_BYTES = "trailing_bytes"
LENGTH_MISMATCH = "length_mismatch"
UNPADDED_DATUM = "unpadded_datum"
#: Every warning a lenient read counts.
WARNINGS = (TRAILING_BYTES, LENGTH_MISMATCH, UNPADDED_DATUM)


def unknown_name(pdu_type: int) -> str:
    """How tools show and count a PDU type dve does not implement."""
    return f"unknown type {pdu_type}"


@dataclass(frozen=True)
class UnknownPdu:
    """A PDU of a type dve does not implement: its header, and its body as received."""

    header: PduHeader
    body: bytes

    @property
    def name(self) -> str:
        return unknown_name(self.header.pdu_type)

    def encode(self) -> bytes:
        return HEADER.pack(*self.header._replace(length=HEADER_SIZE + len(self.body))) + self.body


@dataclass(frozen=True)
class Forgiven:
    """One thing a lenient read forgave, at a byte offset of its datagram."""

    name: str
    offset: int
    detail: str


@dataclass
class Leniency:
    """The explicit opt-in to lenient reading; counts what was forgiven, by name."""

    counts: Counter[str] = field(default_factory=Counter)

    def forgive(self, name: str, offset: int, detail: str) -> Forgiven:
        self.counts[name] += 1
        return Forgiven(name, offset, detail)


#: A PDU a lenient read decoded (one of dve's records, or an unknown type's).
Decoded = AnyPdu | UnknownPdu
#: What one part of a datagram reads as.
Item = Decoded | ProtocolError


@dataclass(frozen=True)
class Part:
    """One PDU of a datagram as read: where it lies, its bytes (repaired where something
    was forgiven) and what they decode to, or the error that rejected them."""

    offset: int
    size: int
    data: bytes
    item: Item


@dataclass
class DatagramRead:
    """The parts of one datagram and what reading them forgave."""

    parts: list[Part] = field(default_factory=list)
    forgiven: list[Forgiven] = field(default_factory=list)


def read_datagram(datagram: bytes | memoryview, leniency: Leniency) -> DatagramRead:
    """Every PDU of a datagram that can be read; each bad one rejected alone."""
    data = bytes(datagram)
    total = len(data)
    out = DatagramRead()
    if total == 0 or total > MAX_PDU_SIZE:
        error = BadBundle("empty datagram") if total == 0 else OversizeMessage(
            f"datagram of {total} bytes above the DIS maximum {MAX_PDU_SIZE}")
        out.parts.append(Part(0, total, data, error))
        return out
    offset = 0
    while offset < total:
        if offset and not _starts_pdu(data, offset):
            out.forgiven.append(leniency.forgive(
                TRAILING_BYTES, offset, f"{total - offset} bytes after the last PDU"))
            break
        part = _read_pdu(data, offset, leniency, out.forgiven)
        out.parts.append(part)
        offset += part.size
    return out


def read_dis(datagram: bytes | memoryview, leniency: Leniency) -> DatagramRead | None:
    """:func:`read_datagram` for a datagram holding at least one readable PDU; None (and
    nothing counted) for one that holds none: not DIS, which callers pass on whole."""
    local = Leniency()
    read = read_datagram(datagram, local)
    if all(isinstance(part.item, ProtocolError) for part in read.parts):
        return None
    leniency.counts.update(local.counts)
    return read


def _starts_pdu(data: bytes, offset: int) -> bool:
    """Whether the bytes at ``offset`` may be a PDU: a header of a version read, or one
    whose Length field frames them (a PDU of a version not read, rejected as such)."""
    rest = len(data) - offset
    if rest < HEADER_SIZE:
        return False
    length = (data[offset + 8] << 8) | data[offset + 9]
    return data[offset] in READABLE_VERSIONS or HEADER_SIZE <= length <= rest


def _read_pdu(data: bytes, offset: int, leniency: Leniency, forgiven: list[Forgiven]) -> Part:
    rest = data[offset:]
    if len(rest) < HEADER_SIZE:
        return Part(offset, len(rest), rest, BadBundle(
            f"{len(rest)} bytes is shorter than the {HEADER_SIZE}-byte PDU header"))
    length = (rest[8] << 8) | rest[9]
    framed = HEADER_SIZE <= length <= len(rest)
    part = rest[:length] if framed else rest
    try:
        pdu, repaired = _decode_padding(part, offset, leniency, forgiven)
        return Part(offset, len(part), repaired, pdu)
    except UnknownPduType:
        return Part(offset, len(part), part, UnknownPdu(PduHeader._make(HEADER.unpack_from(part)),
                                                        part[HEADER_SIZE:]))
    except (LengthMismatch, TruncatedPdu) as exc:  # the layout may still decode completely
        header_error = exc if framed else BadBundle(
            f"PDU at offset {offset} claims {length} bytes, {len(rest)} remain")
    except ProtocolError as exc:
        return Part(offset, len(part), part, exc)
    try:
        cls = pdu_class(rest[2], rest[3])
        size = layout_size(cls, rest) if issubclass(cls, Pdu) else None
    except ProtocolError:
        size = None
    if size is None:
        return Part(offset, len(part), part, header_error)
    try:
        pdu, repaired = _decode_padding(_with_length(rest[:size], size), offset, leniency,
                                        forgiven)
    except ProtocolError as exc:
        return Part(offset, len(part), part, exc)
    forgiven.append(leniency.forgive(
        LENGTH_MISMATCH, offset, f"Length field says {length}, the PDU's layout spans {size}"))
    return Part(offset, length if framed and length >= size else size, repaired, pdu)


def layout_size(cls: type[Pdu], view: bytes) -> int:
    """The bytes a PDU's layout spans at the start of ``view``, from its fixed part and the
    counts it carries; ``len(view)`` when ``view`` ends inside its last padding."""
    fixed = cls.fixed_struct.size
    if len(view) < fixed:
        raise TruncatedPdu(f"{cls.__name__} needs {fixed} bytes, {len(view)} present")
    values = cls.fixed_struct.unpack_from(view)
    end = fixed
    try:
        for name, tail in cls.TAILS:
            count = values[cls._count_slots[name]]
            if count:
                _, end = tail.decode(view, end, count)
    except UnpaddedDatum:
        return len(view)
    return end


def _decode_padding(part: bytes, offset: int, leniency: Leniency,
                    forgiven: list[Forgiven]) -> tuple[AnyPdu, bytes]:
    """Strict decode; a PDU that only lacks its last padding is decoded padded."""
    try:
        return decode(part), part
    except UnpaddedDatum as exc:
        padded = _with_length(part + bytes(exc.missing), len(part) + exc.missing)
        pdu = decode(padded)
        forgiven.append(leniency.forgive(UNPADDED_DATUM, offset, str(exc)))
        return pdu, padded


def _with_length(part: bytes, length: int) -> bytes:
    return part[:8] + length.to_bytes(2, "big") + part[10:]


__all__ = [
    "LENGTH_MISMATCH",
    "TRAILING_BYTES",
    "UNPADDED_DATUM",
    "WARNINGS",
    "DatagramRead",
    "Decoded",
    "Forgiven",
    "Item",
    "Leniency",
    "Part",
    "UnknownPdu",
    "layout_size",
    "read_datagram",
    "read_dis",
    "unknown_name",
]

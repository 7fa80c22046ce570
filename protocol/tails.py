"""Variable-length parts that follow a PDU's fixed layout.

Each tail is held in the PDU as its exact wire bytes (so a received PDU re-encodes
byte for byte and equality is canonical) and parsed into records on attribute access.
Every tail checks its structure when the PDU is decoded.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import Any

from dve.protocol.errors import EncodeError, LengthMismatch, TruncatedPdu, UnpaddedDatum
from dve.protocol.layout import check_raw_lengths, layout_of
from dve.protocol.records import RecordSet, VariableDatum, VariableRecord


def _pad(size: int, unit: int) -> int:
    return -size % unit


def _bytes_for_bits(bits: int) -> int:
    return (bits + 7) // 8


class _RecordSequence:
    """A tail of records whose count field is simply their number."""

    def count_of(self, value: Sequence[Any], given: int | None) -> int:
        if given is not None and given != len(value):
            raise EncodeError(f"count {given} given for {len(value)} records")
        return len(value)


class RecordList(_RecordSequence):
    """``count`` fixed-size records back to back (Variable Parameters, Fixed Datums)."""

    def __init__(self, record_cls: type) -> None:
        self.record_cls = record_cls
        self.layout = layout_of(record_cls)
        self.struct = struct.Struct(">" + self.layout.code)
        self.hint: Any = tuple[record_cls, ...]  # type: ignore[valid-type]

    def encode(self, value: Sequence[Any]) -> bytes:
        pack = self.struct.pack
        to_flat = self.layout.to_flat
        make = self.record_cls._make
        slots = self.layout.raw_slots
        try:
            flats = [to_flat(make(item)) for item in value]
            for flat in flats:
                check_raw_lengths(flat, slots)
            return b"".join(pack(*flat) for flat in flats)
        except (struct.error, TypeError, OverflowError) as exc:
            raise EncodeError(f"bad {self.record_cls.__name__}: {exc}") from exc

    def decode(self, view: memoryview | bytes, offset: int, count: int) -> tuple[bytes, int]:
        end = offset + count * self.struct.size
        if end > len(view):
            raise TruncatedPdu(
                f"{count} {self.record_cls.__name__} records need {end} bytes, PDU has {len(view)}"
            )
        return bytes(view[offset:end]), end

    def parse(self, data: bytes, count: int) -> tuple[Any, ...]:
        from_flat = self.layout.from_flat
        return tuple(from_flat(values) for values in self.struct.iter_unpack(data))


_U32 = struct.Struct(">I")


class U32List(_RecordSequence):
    """``count`` 32-bit unsigned integers back to back: the Fixed and Variable Datum IDs of
    a Data Query PDU (the Data Query Datum Specification record, IEEE 1278.1-2012 §6.2.17).
    """

    hint: Any = tuple[int, ...]

    def encode(self, value: Sequence[Any]) -> bytes:
        try:
            return b"".join(_U32.pack(item) for item in value)
        except struct.error as exc:
            raise EncodeError(f"bad 32-bit identifier: {exc}") from exc

    def decode(self, view: memoryview | bytes, offset: int, count: int) -> tuple[bytes, int]:
        end = offset + 4 * count
        if end > len(view):
            raise TruncatedPdu(f"{count} 32-bit identifiers need {end} bytes, PDU has {len(view)}")
        return bytes(view[offset:end]), end

    def parse(self, data: bytes, count: int) -> tuple[int, ...]:
        return tuple(value for (value,) in _U32.iter_unpack(data))


def _check_padded(view: memoryview | bytes, value_end: int, padding: int, what: str) -> int:
    """The end of a value and its padding; a PDU that ends after the value but inside the
    padding is :class:`UnpaddedDatum` (the one rule for datums and Signal data)."""
    end = value_end + padding
    if end <= len(view):
        return end
    if value_end > len(view):
        raise TruncatedPdu(f"{what} ends at {value_end}, PDU has {len(view)} bytes")
    missing = end - len(view)
    raise UnpaddedDatum(f"{what} lacks {missing} of its {padding} padding bytes", missing)


_DATUM_HEAD = struct.Struct(">II")


class VariableDatums(_RecordSequence):
    """Variable Datum records: id, length in bits, value padded to a 64-bit boundary."""

    hint: Any = tuple[VariableDatum, ...]

    def encode(self, value: Sequence[Any]) -> bytes:
        parts: list[bytes] = []
        for item in value:
            datum = VariableDatum._make(item)
            data = bytes(datum.value)
            bits = 8 * len(data) if datum.length_bits is None else datum.length_bits
            if _bytes_for_bits(bits) != len(data):
                raise EncodeError(f"datum {datum.datum_id}: {bits} bits for {len(data)} bytes")
            try:
                parts.append(_DATUM_HEAD.pack(datum.datum_id, bits))
            except struct.error as exc:
                raise EncodeError(f"bad variable datum: {exc}") from exc
            parts.append(data + bytes(_pad(len(data), 8)))
        return b"".join(parts)

    def decode(self, view: memoryview | bytes, offset: int, count: int) -> tuple[bytes, int]:
        start = offset
        for _ in range(count):
            if offset + 8 > len(view):
                raise TruncatedPdu(f"variable datum header at {offset} runs past the PDU")
            _, bits = _DATUM_HEAD.unpack_from(view, offset)
            size = _bytes_for_bits(bits)
            offset = _check_padded(view, offset + 8 + size, _pad(size, 8), "variable datum")
        return bytes(view[start:offset]), offset

    def parse(self, data: bytes, count: int) -> tuple[VariableDatum, ...]:
        items: list[VariableDatum] = []
        offset = 0
        for _ in range(count):
            datum_id, bits = _DATUM_HEAD.unpack_from(data, offset)
            size = _bytes_for_bits(bits)
            value = data[offset + 8 : offset + 8 + size]
            items.append(VariableDatum(datum_id, value, bits))
            offset += 8 + size + _pad(size, 8)
        return tuple(items)


#: One record set of a Record Specification record (IEEE 1278.1-2012 §6.2.73), 16 bytes:
#: Record ID (32-bit enumeration, SISO-REF-010 Variable Record Type, uid 66), Record Set
#: Serial Number (32-bit unsigned), 32 bits of padding, Record Length (16-bit unsigned, in
#: bits, of one record) and Record Count (16-bit unsigned); then the Record Values, Record
#: Length × Record Count bits, and padding to a 64-bit boundary (§6.2.73).
_RECORD_SET_HEAD = struct.Struct(">IIIHH")


class RecordSets(_RecordSequence):
    """The record sets of a Record Specification record (§6.2.73; Transfer Ownership's
    Record Information), each padded to 64 bits. The count is the record's Number of
    Record Sets, which the PDU's fixed part carries."""

    hint: Any = tuple[RecordSet, ...]

    def encode(self, value: Sequence[Any]) -> bytes:
        parts: list[bytes] = []
        for item in value:
            rs = RecordSet._make(item)
            data = bytes(rs.values)
            if _bytes_for_bits(rs.record_length * rs.record_count) != len(data):
                raise EncodeError(
                    f"record set {rs.record_id}: {rs.record_count} records of "
                    f"{rs.record_length} bits do not make {len(data)} bytes"
                )
            try:
                head = _RECORD_SET_HEAD.pack(
                    rs.record_id, rs.serial_number, 0, rs.record_length, rs.record_count
                )
            except struct.error as exc:
                raise EncodeError(f"bad record set: {exc}") from exc
            parts.append(head + data + bytes(_pad(len(data), 8)))
        return b"".join(parts)

    def decode(self, view: memoryview | bytes, offset: int, count: int) -> tuple[bytes, int]:
        start = offset
        for _ in range(count):
            if offset + _RECORD_SET_HEAD.size > len(view):
                raise TruncatedPdu(f"record set header at {offset} runs past the PDU")
            _, _, _, length, records = _RECORD_SET_HEAD.unpack_from(view, offset)
            size = _bytes_for_bits(length * records)
            offset += _RECORD_SET_HEAD.size + size + _pad(size, 8)
            if offset > len(view):
                raise TruncatedPdu(f"record set of {records}×{length} bits runs past the PDU")
        return bytes(view[start:offset]), offset

    def parse(self, data: bytes, count: int) -> tuple[RecordSet, ...]:
        items: list[RecordSet] = []
        offset = 0
        for _ in range(count):
            rid, serial, _, length, records = _RECORD_SET_HEAD.unpack_from(data, offset)
            size = _bytes_for_bits(length * records)
            body = data[offset + _RECORD_SET_HEAD.size : offset + _RECORD_SET_HEAD.size + size]
            items.append(RecordSet(rid, serial, length, records, body))
            offset += _RECORD_SET_HEAD.size + size + _pad(size, 8)
        return tuple(items)


class BitData:
    """Signal data: ``count`` bits, padded to 32 bits (§7.7.3).

    Data whose padding is missing at the end of the PDU is the same case as an unpadded
    Variable Datum: :class:`UnpaddedDatum`, which only a lenient reader forgives.
    """

    hint: Any = bytes
    #: ``Pdu.fields()`` returns the bit count: it need not be a whole number of bytes.
    keeps_count = True

    def count_of(self, value: bytes, given: int | None) -> int:
        bits = 8 * len(value) if given is None else given
        if _bytes_for_bits(bits) != len(value):
            raise EncodeError(f"{bits} bits of signal data for {len(value)} bytes")
        return bits

    def encode(self, value: bytes) -> bytes:
        data = bytes(value)
        return data + bytes(_pad(len(data), 4))

    def decode(self, view: memoryview | bytes, offset: int, count: int) -> tuple[bytes, int]:
        size = _bytes_for_bits(count)
        end = _check_padded(view, offset + size, _pad(size, 4), "signal data")
        return bytes(view[offset:end]), end

    def parse(self, data: bytes, count: int) -> bytes:
        return data[: _bytes_for_bits(count)]


class OctetData(_RecordSequence):
    """``count`` octets as they are: the Transmitter PDU's modulation parameters and
    antenna pattern (§7.7.2), whose length fields count octets and whose contents the
    sender pads as its record needs."""

    hint: Any = bytes

    def encode(self, value: bytes) -> bytes:
        return bytes(value)

    def decode(self, view: memoryview | bytes, offset: int, count: int) -> tuple[bytes, int]:
        end = offset + count
        if end > len(view):
            raise TruncatedPdu(f"{count} octets at {offset} run past the PDU of {len(view)}")
        return bytes(view[offset:end]), end

    def parse(self, data: bytes, count: int) -> bytes:
        return data


_VARIABLE_RECORD_HEAD = struct.Struct(">IH")


class VariableRecords(_RecordSequence):
    """Records in the standard variable record format (§6.2.82), each padded to 64 bits:
    type, length in octets (the whole record), then its fields (Variable Transmitter
    Parameters, §6.2.95)."""

    hint: Any = tuple[VariableRecord, ...]

    def encode(self, value: Sequence[Any]) -> bytes:
        parts: list[bytes] = []
        for item in value:
            rec = VariableRecord._make(item)
            data = bytes(rec.data)
            size = _VARIABLE_RECORD_HEAD.size + len(data)
            try:
                parts.append(_VARIABLE_RECORD_HEAD.pack(rec.record_type, size + _pad(size, 8)))
            except struct.error as exc:
                raise EncodeError(f"bad variable record: {exc}") from exc
            parts.append(data + bytes(_pad(size, 8)))
        return b"".join(parts)

    def decode(self, view: memoryview | bytes, offset: int, count: int) -> tuple[bytes, int]:
        start = offset
        for _ in range(count):
            if offset + _VARIABLE_RECORD_HEAD.size > len(view):
                raise TruncatedPdu(f"variable record header at {offset} runs past the PDU")
            _, length = _VARIABLE_RECORD_HEAD.unpack_from(view, offset)
            if length < _VARIABLE_RECORD_HEAD.size:
                raise LengthMismatch(f"variable record of {length} octets, shorter than its head")
            offset += length
            if offset > len(view):
                raise TruncatedPdu(f"variable record of {length} octets runs past the PDU")
        return bytes(view[start:offset]), offset

    def parse(self, data: bytes, count: int) -> tuple[VariableRecord, ...]:
        items: list[VariableRecord] = []
        offset = 0
        for _ in range(count):
            record_type, length = _VARIABLE_RECORD_HEAD.unpack_from(data, offset)
            body = data[offset + _VARIABLE_RECORD_HEAD.size : offset + length]
            items.append(VariableRecord(record_type, body))
            offset += length
        return tuple(items)


Tail = (
    RecordList | U32List | VariableDatums | RecordSets | BitData | OctetData | VariableRecords
)

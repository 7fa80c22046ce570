"""Transfer Ownership (type 35) against a byte layout built by hand from the standard.

No peer checks this PDU (Wireshark 4.0 shows only its header, neither open-dis has it), so
the layout is written out here field by field from IEEE 1278.1-2012 §7.8.4 (the PDU) and
§6.2.73 (the Record Specification record that carries its record sets).
"""

from __future__ import annotations

import struct

from dve.protocol.codec import decode, encode
from dve.protocol.header import PduHeader, ProtocolFamily
from dve.protocol.pdus import TransferOwnershipPdu
from dve.protocol.records import EntityId, RecordSet


def _standard_bytes() -> bytes:
    """Two record sets: three 32-bit records (12 bytes + 4 padding) and one 12-bit record
    (2 bytes + 6 padding), each set padded to a 64-bit boundary."""
    body = b"".join([
        struct.pack(">HHH", 1, 2, 3),  # Originating Entity ID (§6.2.28)
        struct.pack(">HHH", 4, 5, 6),  # Receiving Entity ID
        struct.pack(">I", 0xDEADBEEF),  # Request ID
        struct.pack(">B", 1),  # Required Reliability Service (uid 74: unacknowledged)
        struct.pack(">B", 2),  # Transfer Type (uid 224)
        struct.pack(">HHH", 7, 8, 9),  # Transfer Entity ID
        struct.pack(">I", 2),  # Record Specification: Number of Record Sets (§6.2.73)
        # record set 1: Record ID, Serial Number, 32 bits padding, Record Length (bits),
        # Record Count, Record Values, padding to 64 bits
        struct.pack(">IIIHH", 0x11223344, 5, 0, 32, 3), b"abcdefghijkl", bytes(4),
        struct.pack(">IIIHH", 9, 1, 0, 12, 1), b"\xab\xc0", bytes(6),
    ])
    length = 12 + len(body)
    header = struct.pack(">BBBBIHBB", 7, 3, 35, int(ProtocolFamily.ENTITY_MANAGEMENT),
                         0x1234, length, 0, 0)
    return header + body


def _ours() -> TransferOwnershipPdu:
    return TransferOwnershipPdu(
        header=PduHeader(exercise_id=3, timestamp=0x1234),
        originating_id=EntityId(1, 2, 3), receiving_id=EntityId(4, 5, 6),
        request_id=0xDEADBEEF, required_reliability_service=1, transfer_type=2,
        transfer_entity_id=EntityId(7, 8, 9),
        record_sets=[RecordSet(0x11223344, 5, 32, 3, b"abcdefghijkl"),
                     RecordSet(9, 1, 12, 1, b"\xab\xc0")],
    )


def test_transfer_ownership_is_the_standards_bytes() -> None:
    expected = _standard_bytes()
    assert len(expected) == 40 + 16 + 16 + 16 + 8
    assert encode(_ours()) == expected
    decoded = decode(expected)
    assert decoded == _ours()
    assert decoded.number_of_record_sets == 2
    assert decoded.record_sets[1] == RecordSet(9, 1, 12, 1, b"\xab\xc0")


def test_fixed_part_offsets_follow_the_standard() -> None:
    """Each field where §7.8.4 puts it: the record count at 36, the first set at 40."""
    data = encode(_ours())
    assert data[24:28] == b"\xde\xad\xbe\xef"
    assert data[28] == 1 and data[29] == 2
    assert data[30:36] == struct.pack(">HHH", 7, 8, 9)
    assert data[36:40] == struct.pack(">I", 2)
    assert struct.unpack_from(">IIIHH", data, 40) == (0x11223344, 5, 0, 32, 3)
    assert struct.unpack_from(">IIIHH", data, 72) == (9, 1, 0, 12, 1)

"""The 12-byte DIS 7 PDU header and DIS timestamps.

Layout (IEEE 1278.1-2012 §6.2.66, big-endian): version u8, exercise id u8, PDU type u8,
protocol family u8, timestamp u32, length u16, PDU status u8, padding u8.
"""

from __future__ import annotations

import struct
from enum import IntEnum
from typing import NamedTuple

import numpy as np

from dve.protocol.errors import BadVersion, LengthMismatch, OversizeMessage, TruncatedPdu

HEADER = struct.Struct(">BBBBIHBB")
HEADER_SIZE = HEADER.size
DIS_VERSION = 7
#: The oldest version read: DIS 4 (IEEE 1278-1993), DIS 5 (IEEE 1278.1-1995) and DIS 6
#: (IEEE 1278.1a-1998) lay out every PDU dve models in the same bytes as DIS 7 (the
#: header's last two bytes were padding before DIS 7 named them PDU status and padding).
OLDEST_READABLE_VERSION = 4
#: Versions read (a contiguous range, so hot paths test two bounds); encode writes 7 only.
READABLE_VERSIONS = frozenset(range(OLDEST_READABLE_VERSION, DIS_VERSION + 1))
#: How a rejection names what is read.
READABLE_TEXT = f"reads {OLDEST_READABLE_VERSION} to {DIS_VERSION}"
#: The largest PDU the standard allows (the length field is 16 bits, DIS caps it at 8192).
MAX_PDU_SIZE = 8192

#: One timestamp unit: 3600 s / 2**31 (the top 31 bits count units past the hour).
TIMESTAMP_UNIT_S = 3600.0 / 2**31
_UNITS_PER_HOUR = 2**31


class ProtocolFamily(IntEnum):
    """DIS protocol families (SISO-REF-010) used by dve, plus dve's private family."""

    OTHER = 0
    ENTITY_INFORMATION = 1
    WARFARE = 2
    LOGISTICS = 3
    RADIO_COMMUNICATIONS = 4
    SIMULATION_MANAGEMENT = 5
    DISTRIBUTED_EMISSION = 6
    ENTITY_MANAGEMENT = 7
    #: dve's private family for its extension PDUs (experimental range, msgpack bodies).
    DVE_EXTENSION = 150


class PduType(IntEnum):
    """The standard PDU types dve reads and writes (SISO-REF-010 numbers)."""

    ENTITY_STATE = 1
    FIRE = 2
    DETONATION = 3
    COLLISION = 4
    CREATE_ENTITY = 11
    REMOVE_ENTITY = 12
    START_RESUME = 13
    STOP_FREEZE = 14
    ACKNOWLEDGE = 15
    ACTION_REQUEST = 16
    ACTION_RESPONSE = 17
    DATA_QUERY = 18
    SET_DATA = 19
    DATA = 20
    EVENT_REPORT = 21
    COMMENT = 22
    ELECTROMAGNETIC_EMISSION = 23
    DESIGNATOR = 24
    TRANSMITTER = 25
    SIGNAL = 26
    RECEIVER = 27
    IFF = 28
    TRANSFER_OWNERSHIP = 35
    ENTITY_STATE_UPDATE = 67


class PduHeader(NamedTuple):
    """The PDU header record; ``length`` is filled by the encoder."""

    protocol_version: int = DIS_VERSION
    exercise_id: int = 1
    pdu_type: int = 0
    protocol_family: int = 0
    timestamp: int = 0
    length: int = 0
    pdu_status: int = 0
    padding: int = 0


def parse_header(data: bytes | memoryview) -> PduHeader:
    """Read and check the header of one PDU whose bytes are exactly ``data``."""
    size = len(data)
    if size < HEADER_SIZE:
        raise TruncatedPdu(f"{size} bytes is shorter than the {HEADER_SIZE}-byte PDU header")
    header = PduHeader._make(HEADER.unpack_from(data))
    if header.protocol_version not in READABLE_VERSIONS:
        raise BadVersion(f"protocol version {header.protocol_version} ({READABLE_TEXT})")
    if header.length > MAX_PDU_SIZE:
        raise OversizeMessage(f"PDU length {header.length} above the DIS maximum {MAX_PDU_SIZE}")
    if header.length != size:
        if header.length > size:
            raise TruncatedPdu(f"header says {header.length} bytes, only {size} present")
        raise LengthMismatch(f"header says {header.length} bytes, datagram part has {size}")
    return header


def dis_timestamp(seconds_past_hour: float, absolute: bool = True) -> int:
    """DIS timestamp for a time past the hour; ``absolute`` sets the low bit.

    Time is an argument, never read from a clock here (sans-I/O): the caller passes
    ``time.time() % 3600`` for absolute time or its own simulation time.
    """
    units = int((seconds_past_hour % 3600.0) / TIMESTAMP_UNIT_S) % _UNITS_PER_HOUR
    return (units << 1) | (1 if absolute else 0)


def dis_timestamps(seconds_past_hour: np.ndarray | float,
                   absolute: np.ndarray | bool = False) -> np.ndarray:
    """Vectorised :func:`dis_timestamp`: uint32 stamps of times past the hour (broadcast
    against ``absolute``, per-PDU flags or one for all), the same units and rounding."""
    seconds = np.asarray(seconds_past_hour, np.float64)
    units = (np.mod(seconds, 3600.0) / TIMESTAMP_UNIT_S).astype(np.uint64) % _UNITS_PER_HOUR
    flags = np.asarray(absolute).astype(np.uint64) & np.uint64(1)
    return ((units << np.uint64(1)) | flags).astype(np.uint32)


def with_timestamp(encoded: bytes, timestamp: int) -> bytes:
    """One encoded PDU with its header's timestamp (bytes 4-7) replaced: a sender stamps
    what it sends at the moment it sends it, whoever built the PDU."""
    return encoded[:4] + timestamp.to_bytes(4, "big") + encoded[8:]


def timestamp_seconds(timestamp: int) -> tuple[float, bool]:
    """Seconds past the hour and the absolute flag of a DIS timestamp."""
    return (timestamp >> 1) * TIMESTAMP_UNIT_S, bool(timestamp & 1)

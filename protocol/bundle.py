"""Bundling: several PDUs in one datagram, as DIS allows (IEEE 1278.1 §5.3.3.2).

Unbundling walks the header length fields; a datagram whose lengths do not add up
exactly is rejected whole, since nothing after a bad length can be trusted.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable

from dve.protocol.errors import BadBundle, OversizeMessage
from dve.protocol.header import HEADER_SIZE, MAX_PDU_SIZE

#: The size that crosses common networks without IP fragmentation.
DEFAULT_BUNDLE_SIZE = 1400

_LENGTH = struct.Struct(">H")
_LENGTH_OFFSET = 8


def check_bundle_size(max_size: int) -> int:
    """Validate a configured bundle size (one PDU header up to the DIS maximum)."""
    if not HEADER_SIZE <= max_size <= MAX_PDU_SIZE:
        raise ValueError(f"bundle size {max_size} outside {HEADER_SIZE}..{MAX_PDU_SIZE} bytes")
    return max_size


def bundle(pdus: Iterable[bytes], max_size: int = DEFAULT_BUNDLE_SIZE) -> list[bytes]:
    """Pack encoded PDUs, in order, into as few datagrams of at most ``max_size`` as fit.

    A PDU larger than ``max_size`` travels alone (it is still within the DIS maximum);
    one above 8192 bytes is refused.
    """
    check_bundle_size(max_size)
    datagrams: list[bytes] = []
    current: list[bytes] = []
    used = 0
    for pdu in pdus:
        size = len(pdu)
        if size > MAX_PDU_SIZE:
            raise OversizeMessage(f"PDU of {size} bytes above the DIS maximum {MAX_PDU_SIZE}")
        if current and used + size > max_size:
            datagrams.append(b"".join(current))
            current, used = [], 0
        current.append(pdu)
        used += size
    if current:
        datagrams.append(b"".join(current))
    return datagrams


def bundle_fixed(block: bytes, pdu_size: int, max_size: int = DEFAULT_BUNDLE_SIZE) -> list[bytes]:
    """Split a block of equal-size PDUs (the batch codec's output) into datagrams."""
    check_bundle_size(max_size)
    if pdu_size <= 0 or len(block) % pdu_size:
        raise ValueError(
            f"block of {len(block)} bytes is not a whole number of {pdu_size}-byte PDUs"
        )
    step = max(1, max_size // pdu_size) * pdu_size
    return [block[start : start + step] for start in range(0, len(block), step)]


def unbundle(datagram: bytes | memoryview) -> list[memoryview]:
    """Split a datagram into its PDUs, checking that the length fields add up.

    The whole datagram is checked before anything is returned, so a consumer never
    acts on the front half of a forged bundle.
    """
    view = memoryview(datagram)
    total = len(view)
    if total > MAX_PDU_SIZE:
        raise OversizeMessage(f"datagram of {total} bytes above the DIS maximum {MAX_PDU_SIZE}")
    if total == 0:
        raise BadBundle("empty datagram")
    parts: list[memoryview] = []
    offset = 0
    while offset < total:
        if total - offset < HEADER_SIZE:
            raise BadBundle(
                f"{total - offset} trailing bytes at offset {offset}, shorter than a header"
            )
        (length,) = _LENGTH.unpack_from(view, offset + _LENGTH_OFFSET)
        if length < HEADER_SIZE:
            raise BadBundle(f"PDU at offset {offset} claims length {length}, below the header size")
        if offset + length > total:
            raise BadBundle(
                f"PDU at offset {offset} claims {length} bytes, only {total - offset} remain"
            )
        parts.append(view[offset : offset + length])
        offset += length
    return parts

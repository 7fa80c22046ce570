"""Reading a ``.dvr`` file whatever state its writer left it in: find every readable
record chunk, report the damage, and rewrite a damaged file whole (:func:`repaired`).

A writer killed at any instant leaves a file that reads up to its last complete chunk. A
closed file ends with a trailer pointing at its final index, so opening it is O(1); any
other file is walked, chunk by chunk, checking every CRC, and a damaged chunk is reported
and skipped (the walk resynchronises on the next chunk magic whose CRC holds).
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dve.protocol.session_file.format import (
    CHUNK_HEAD,
    CHUNK_HEAD_SIZE,
    CHUNK_MAGIC,
    INDEX_DTYPE,
    KIND_INDEX,
    KIND_RECORDS,
    TRAILER,
    TRAILER_MAGIC,
    TRAILER_SIZE,
    DamagedChunk,
    SessionHeader,
    decode_header,
    decode_index_body,
    decode_record_body,
    encode_index,
    encode_trailer,
    read_chunk,
)


@dataclass(frozen=True)
class Damage:
    """Bytes a reader had to skip, and why."""

    offset: int
    length: int
    reason: str

    def __str__(self) -> str:
        return f"{self.length} bytes at offset {self.offset} skipped: {self.reason}"


@dataclass
class SessionScan:
    """Where a file's record chunks are, and what was wrong with it."""

    header: SessionHeader
    #: One INDEX_DTYPE row per readable record chunk, in file order.
    chunks: np.ndarray
    damage: list[Damage] = field(default_factory=list)
    #: True when the final index and trailer were found (the writer closed the file).
    closed: bool = False
    #: Where the last good chunk ends: what a repair keeps.
    end: int = 0

    @property
    def duration_ns(self) -> int:
        return int(self.chunks["last_ns"].max()) if len(self.chunks) else 0

    @property
    def records(self) -> int:
        return int(self.chunks["count"].sum())

    def warnings(self) -> list[str]:
        out = [str(d) for d in self.damage]
        if not self.closed:
            out.append("file was not closed (no final index): read by scanning its chunks")
        return out


def scan(data: Any) -> SessionScan:
    """Find every readable record chunk; damage is reported in the result, never raised.

    A closed file is read through its trailer and final index. Any other file is walked
    frame by frame with every CRC checked; at damage the walk resumes at the next chunk
    magic whose chunk verifies, so only the damaged chunk is lost.
    """
    view = memoryview(data)
    header, start = decode_header(view)
    closed = _closed_index(view, start)
    if closed is not None:
        return SessionScan(header, closed, closed=True, end=len(view) - TRAILER_SIZE)
    entries: list[tuple[int, int, int, int]] = []
    damage: list[Damage] = []
    pos, good_end, size = start, start, len(view)
    while pos < size:
        if size - pos == TRAILER_SIZE and bytes(view[pos : pos + 4]) == TRAILER_MAGIC:
            break  # a trailer whose index was damaged: nothing after it
        try:
            kind = _kind_at(view, pos)
            body = read_chunk(view, pos, kind)
            if kind == KIND_RECORDS:
                chunk = decode_record_body(body)
                if len(chunk):
                    entries.append(
                        (int(chunk.time_ns.min()), int(chunk.time_ns.max()), pos, len(chunk))
                    )
            else:
                decode_index_body(body)
        except (DamagedChunk, ValueError, struct.error) as exc:
            resume = _resync(view, pos + 1)
            reason = exc.args[0] if isinstance(exc, DamagedChunk) else str(exc)
            if resume is None:
                damage.append(Damage(pos, size - pos, f"incomplete or damaged tail: {reason}"))
                break
            damage.append(Damage(pos, resume - pos, f"damaged chunk: {reason}"))
            pos = resume
            continue
        pos += CHUNK_HEAD_SIZE + len(body)
        good_end = pos
    chunks = np.array(entries, INDEX_DTYPE) if entries else np.zeros(0, INDEX_DTYPE)
    return SessionScan(header, chunks, damage, closed=False, end=good_end)


def _kind_at(view: memoryview, pos: int) -> int:
    if pos + CHUNK_HEAD_SIZE > len(view):
        raise DamagedChunk(pos, f"chunk header cut short ({len(view) - pos} bytes left)")
    magic, kind, _, _, _ = CHUNK_HEAD.unpack_from(view, pos)
    if magic != CHUNK_MAGIC or kind not in (KIND_RECORDS, KIND_INDEX):
        raise DamagedChunk(pos, f"no chunk here (magic {magic.hex()}, kind {kind})")
    return kind


def _resync(view: memoryview, pos: int) -> int | None:
    """The next offset at or after ``pos`` where a whole, CRC-valid chunk starts."""
    whole = view.obj if len(view) == len(memoryview(view.obj)) else None
    raw = whole if hasattr(whole, "find") else bytes(view)  # bytes, bytearray, mmap search
    while True:
        found = raw.find(CHUNK_MAGIC, pos)
        if found < 0:
            return None
        try:
            read_chunk(view, found, _kind_at(view, found))
        except DamagedChunk:
            pos = found + 1
            continue
        return found


def _closed_index(view: memoryview, start: int) -> np.ndarray | None:
    """The final index of a closed file, or None when there is no valid trailer."""
    if len(view) < start + TRAILER_SIZE:
        return None
    magic, offset, crc = TRAILER.unpack_from(view, len(view) - TRAILER_SIZE)
    if magic != TRAILER_MAGIC or zlib.crc32(TRAILER_MAGIC + struct.pack("<Q", offset)) != crc:
        return None
    if not start <= offset < len(view) - TRAILER_SIZE:
        return None
    try:
        return decode_index_body(read_chunk(view, offset, KIND_INDEX)).copy()
    except (DamagedChunk, ValueError, struct.error):
        return None


def repaired(data: Any) -> tuple[bytes, SessionScan]:
    """A rewritten file: header, every readable chunk, a fresh final index and trailer."""
    view = memoryview(data)
    found = scan(view)
    _, start = decode_header(view)
    out = bytearray(view[:start])
    kept = []
    for i, offset in enumerate(found.chunks["offset"].tolist()):
        try:  # a closed file's index names chunks that were not checked yet
            body = read_chunk(view, offset, KIND_RECORDS)
        except DamagedChunk as exc:
            found.damage.append(Damage(offset, 0, f"damaged chunk: {exc.args[0]}"))
            continue
        entry = found.chunks[i].copy()
        entry["offset"] = len(out)
        kept.append(entry)
        out += view[offset : offset + CHUNK_HEAD_SIZE + len(body)]
    index_offset = len(out)
    out += encode_index(np.array(kept, INDEX_DTYPE) if kept else np.zeros(0, INDEX_DTYPE))
    out += encode_trailer(index_offset)
    return bytes(out), found


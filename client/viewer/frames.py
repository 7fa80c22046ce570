"""The viewer's binary frame: struct-of-arrays float32 blocks behind a small header.

One frame carries everything that changes every animation frame (poses, update ages,
collision flashes, tool forces, interest cells, stats), so the page never parses JSON per
entity. It is built once per tick and the same bytes go to every page. Layout, all little
endian and 4-byte aligned so the page reads each block as a ``Float32Array`` view:

    header  magic "DVEF" | u32 sequence | f64 time (s) | u32 roster version | u32 block count
    block   4-char ASCII tag | u32 rows | u32 columns | rows * columns float32, row-major

Rows of the per-entity blocks follow the roster (sent as JSON when it changes) whose version
the header names; a page that sees a gap in ``sequence`` knows it dropped frames.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

MAGIC = b"DVEF"
HEADER = struct.Struct("<4sIdII")
BLOCK = struct.Struct("<4sII")
_FLOAT = np.dtype("<f4")


class FrameFormatError(ValueError):
    """Bytes that are not a viewer frame (bad magic, bad tag, cut short, trailing data)."""


@dataclass(frozen=True)
class ViewerFrame:
    """A decoded frame: header fields and the blocks by tag, each ``(rows, columns)``."""

    sequence: int
    time: float
    roster: int
    blocks: dict[str, np.ndarray]


def _tag(name: str) -> bytes:
    tag = name.encode("ascii", "strict") if name.isascii() else b""
    if len(tag) != 4:
        raise FrameFormatError(f"block tag {name!r} is not 4 ASCII characters")
    return tag


def encode_frame(sequence: int, time: float, roster: int,
                 blocks: Mapping[str, np.ndarray]) -> bytes:
    """One frame; a 1-D block is one column. Values are stored as float32."""
    parts = [HEADER.pack(MAGIC, sequence & 0xFFFFFFFF, float(time), roster & 0xFFFFFFFF,
                         len(blocks))]
    for name, values in blocks.items():
        array = np.asarray(values, _FLOAT)
        if array.ndim == 1:
            array = array.reshape(-1, 1)
        if array.ndim != 2:
            raise FrameFormatError(f"block {name!r} must be 1-D or 2-D, got {array.shape}")
        parts.append(BLOCK.pack(_tag(name), *array.shape))
        parts.append(np.ascontiguousarray(array).tobytes())
    return b"".join(parts)


def decode_frame(data: bytes) -> ViewerFrame:
    """The inverse of :func:`encode_frame` (the page's reader, in Python for checks)."""
    if len(data) < HEADER.size:
        raise FrameFormatError(f"frame of {len(data)} bytes is shorter than its header")
    magic, sequence, time, roster, count = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise FrameFormatError(f"bad magic {magic!r}")
    blocks: dict[str, np.ndarray] = {}
    offset = HEADER.size
    for _ in range(count):
        if offset + BLOCK.size > len(data):
            raise FrameFormatError(f"block header cut short at byte {offset}")
        tag, rows, columns = BLOCK.unpack_from(data, offset)
        offset += BLOCK.size
        size = rows * columns * _FLOAT.itemsize
        if offset + size > len(data):
            raise FrameFormatError(f"block {tag!r} needs {size} bytes, {len(data) - offset} left")
        try:
            name = tag.decode("ascii")
        except UnicodeDecodeError:
            raise FrameFormatError(f"block tag {tag!r} is not ASCII") from None
        blocks[name] = np.frombuffer(data, _FLOAT, rows * columns, offset).reshape(rows, columns)
        offset += size
    if offset != len(data):
        raise FrameFormatError(f"{len(data) - offset} bytes after the last block")
    return ViewerFrame(sequence, time, roster, blocks)

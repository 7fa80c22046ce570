"""Move fixed-size big-endian records between struct-of-arrays and bytes in word planes.

Writing N records column by column into a structured array costs one strided pass over
all N rows per field, about 4 ns a row each whatever the field's size, because every row
is its own cache line; an Entity State PDU has about forty numbers. Here every record is
instead seen as ``itemsize / 8`` big-endian 64-bit words, and a chunk of records as one
contiguous row of native words per word position (a "plane"). Each number is copied into
(or out of) its typed slot of its plane, which stays in cache, and the planes are
transposed into records once per chunk; the transposition also swaps the byte order.
The plan is compiled from the same structured dtype that documents the wire layout, so the
dtype stays the one statement of where every field lies.
"""

from __future__ import annotations

import ctypes
import platform
import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

import numpy as np

_WORD = 8
#: Rows per transposition step: 512 records (72 KiB for an ESPDU) stay in cache, which
#: makes the transposition of a whole block several times faster than one numpy copy.
_BLOCK_ROWS = 512
#: Rows per pass over the elements: the planes of 16,384 records (2.4 MiB for an ESPDU)
#: stay in the outer caches while all fields are copied in or out, instead of every field
#: streaming the whole block through memory (measured 2.7x faster for 100k ESPDUs).
_CHUNK_ROWS = 16384


@dataclass(frozen=True)
class _Element:
    """One number of a record: which column (and which of its trailing items), where."""

    column: str
    index: int | None
    word: int
    shift: int
    size: int
    kind: str  # "u", "i" or "f"


@dataclass(frozen=True)
class _ByteRun:
    """A byte-string field (characters, opaque bytes): copied bytewise into its words."""

    column: str
    offset: int
    size: int


class WordPlan:
    """The word-plane encoding of one structured dtype (itemsize a multiple of 8)."""

    def __init__(self, dtype: np.dtype) -> None:
        if dtype.itemsize % _WORD:
            raise ValueError(f"record size {dtype.itemsize} is not a whole number of words")
        self.dtype = dtype
        self.n_words = dtype.itemsize // _WORD
        self.elements: list[_Element] = []
        self.byte_runs: list[_ByteRun] = []
        self.shapes: dict[str, tuple[int, ...]] = {}
        self.native: dict[str, np.dtype] = {}
        self._scratch = threading.local()
        for name in dtype.names:
            field_dtype, offset = dtype.fields[name][:2]
            self._add(name, field_dtype, offset)

    def _add(self, name: str, field_dtype: np.dtype, offset: int) -> None:
        if field_dtype.names:  # a nested record: its parts become the column's items
            parts = [field_dtype.fields[p][:2] for p in field_dtype.names]
            self.shapes[name] = (len(parts),)
            self.native[name] = _common_integer(field_dtype[p] for p in field_dtype.names)
            for i, (part, part_offset) in enumerate(parts):
                self._number(name, i, part, offset + part_offset)
        elif field_dtype.subdtype is not None:  # before "V": a subarray dtype is kind V
            base, shape = field_dtype.subdtype
            count = int(np.prod(shape))
            self.shapes[name] = (count,)
            self.native[name] = base.newbyteorder("=")
            for i in range(count):
                self._number(name, i, base, offset + i * base.itemsize)
        elif field_dtype.kind in "SV":
            self.shapes[name] = ()
            self.native[name] = field_dtype
            self.byte_runs.append(_ByteRun(name, offset, field_dtype.itemsize))
        else:
            self.shapes[name] = ()
            self.native[name] = field_dtype.newbyteorder("=")
            self._number(name, None, field_dtype, offset)

    def _number(self, column: str, index: int | None, dtype: np.dtype, offset: int) -> None:
        within = offset % _WORD
        if within + dtype.itemsize > _WORD:
            raise ValueError(f"{column} at byte {offset} straddles a 64-bit word")
        if within % dtype.itemsize:
            raise ValueError(f"{column} at byte {offset} is not aligned to its size")
        shift = (_WORD - within - dtype.itemsize) * 8
        element = _Element(column, index, offset // _WORD, shift, dtype.itemsize, dtype.kind)
        self.elements.append(element)

    def _scratch_planes(self, rows: int) -> tuple[np.ndarray, list[np.ndarray]]:
        """This thread's word planes for up to ``rows`` rows and each element's typed slot
        in them, kept between calls: a fresh 2.4 MiB array a call costs page faults, and
        encode sets every slot it later reads."""
        scratch = getattr(self._scratch, "planes", None)
        if scratch is None or scratch[0].shape[1] < rows:
            planes = np.empty((self.n_words, rows), np.uint64)
            scratch = self._scratch.planes = (
                planes, [_element_view(planes, el) for el in self.elements])
        return scratch

    def encode(self, columns: Mapping[str, np.ndarray | int], n: int) -> bytearray:
        """Records from columns: arrays of ``n`` rows, or one integer for a constant field."""
        constants: list[tuple[int, int]] = []
        arrays: list[tuple[int, np.ndarray]] = []
        for index, el in enumerate(self.elements):
            value = columns[el.column]
            if isinstance(value, int | np.integer):
                constants.append((index, int(value) & ((1 << (8 * el.size)) - 1)))
            else:
                arrays.append((index, value if el.index is None else value[:, el.index]))
        out = uninitialized_bytearray(n * self.dtype.itemsize)  # every byte is written
        records = np.frombuffer(out, ">u8").reshape(n, self.n_words)
        runs = [
            (_run_view(out, run, self.dtype.itemsize),
             np.ascontiguousarray(columns[run.column]).view(f"V{run.size}").reshape(n))
            for run in self.byte_runs
        ]

        planes, views = self._scratch_planes(min(n, _CHUNK_ROWS))
        for start in range(0, n, _CHUNK_ROWS):
            stop = min(start + _CHUNK_ROWS, n)
            rows = stop - start
            for index, value in constants:
                views[index][:rows] = value
            for index, column in arrays:
                np.copyto(views[index][:rows], column[start:stop], casting="unsafe")
            _planes_to_records(records[start:stop], planes[:, :rows])
            for target, raw in runs:
                target[start:stop] = raw[start:stop]
        return out

    def decode(self, block: bytes | memoryview) -> dict[str, np.ndarray]:
        """Native-endian columns of every field; multi-item columns come column-major."""
        records = np.frombuffer(block, ">u8").reshape(-1, self.n_words)
        n = len(records)
        out = self._columns(n)
        targets = [(index, out[el.column] if el.index is None else out[el.column][:, el.index])
                   for index, el in enumerate(self.elements)]
        runs = [(out[run.column].view(f"V{run.size}"), _run_view(block, run, self.dtype.itemsize))
                for run in self.byte_runs]

        planes, views = self._scratch_planes(min(n, _CHUNK_ROWS))
        for start in range(0, n, _CHUNK_ROWS):
            stop = min(start + _CHUNK_ROWS, n)
            rows = stop - start
            _records_to_planes(planes[:, :rows], records[start:stop])
            for index, column in targets:
                np.copyto(column[start:stop], views[index][:rows], casting="unsafe")
            for target, raw in runs:
                target[start:stop] = raw[start:stop]
        return out

    def _columns(self, n: int) -> dict[str, np.ndarray]:
        """Empty column-major columns of ``n`` rows, all carved from one allocation.

        Eighteen separate arrays of up to 2.4 MiB cost eighteen allocations, and in a loop
        of large blocks glibc hands them back to the kernel and faults them in afresh each
        time (measured: half the page faults of a 100,000-PDU decode go with one block).
        """
        layout: list[tuple[str, tuple[int, ...], np.dtype, int]] = []
        size = 0
        for name, shape in self.shapes.items():
            dtype = self.native[name]
            layout.append((name, shape, dtype, size))
            size += -(-n * int(np.prod(shape)) * dtype.itemsize // _WORD) * _WORD
        block = np.empty(size, np.uint8)
        return {
            name: np.ndarray((n, *shape), dtype, block, offset,
                             (dtype.itemsize, *(n * dtype.itemsize for _ in shape)))
            for name, shape, dtype, offset in layout
        }


def _common_integer(parts: Iterable[np.dtype]) -> np.dtype:
    """One native integer type for every part of a nested record: the parts of an Entity
    Type record are all unsigned and fit 16 bits, half the bytes of an int32 column."""
    parts = list(parts)
    if all(part.kind == "u" for part in parts):
        return np.dtype(f"u{max(part.itemsize for part in parts)}")
    return np.dtype(np.int64)  # signed parts: wide enough for any mix


def _bytearray_allocator() -> Callable[[int], bytearray]:
    """``PyByteArray_FromStringAndSize(NULL, n)``: a bytearray the C API leaves unfilled.

    ``bytearray(n)`` zero-fills, 0.5 ms for 100,000 ESPDUs that the transposition then
    overwrites whole (every word of every record). Falls back to ``bytearray`` where
    the C API is not reachable (not CPython).
    """
    api = getattr(ctypes, "pythonapi", None)
    if api is None or platform.python_implementation() != "CPython":
        return bytearray
    make = api.PyByteArray_FromStringAndSize
    make.restype = ctypes.py_object
    make.argtypes = (ctypes.c_char_p, ctypes.c_ssize_t)
    return lambda n: make(None, n)


uninitialized_bytearray = _bytearray_allocator()


def _run_view(buffer: bytes | bytearray | memoryview, run: _ByteRun, itemsize: int) -> np.ndarray:
    """The run's bytes in every record as one opaque item a record: one memcpy per row."""
    n = len(buffer) // itemsize
    if not n:
        return np.empty(0, f"V{run.size}")
    return np.ndarray((n,), f"V{run.size}", buffer, run.offset, (itemsize,))


def _element_view(planes: np.ndarray, el: _Element) -> np.ndarray:
    """The element's slot in every plane row, typed as the element.

    Planes hold native (little-endian) words that become big-endian on transposition, so
    a field ``shift`` bits up its word is the ``shift / 8 / size``-th item of its size.
    """
    typed = planes.view(np.dtype(f"{el.kind}{el.size}"))
    per_word = _WORD // el.size
    return typed.reshape(len(planes), -1, per_word)[el.word, :, el.shift // (8 * el.size)]


def _planes_to_records(records: np.ndarray, planes: np.ndarray) -> None:
    """``records[...] = planes.T`` in row blocks small enough to stay in cache."""
    for start in range(0, len(records), _BLOCK_ROWS):
        records[start : start + _BLOCK_ROWS] = planes[:, start : start + _BLOCK_ROWS].T


def _records_to_planes(planes: np.ndarray, records: np.ndarray) -> None:
    """``planes[...] = records.T`` in row blocks small enough to stay in cache."""
    for start in range(0, len(records), _BLOCK_ROWS):
        planes[:, start : start + _BLOCK_ROWS] = records[start : start + _BLOCK_ROWS].T

"""Move fixed-size big-endian records between struct-of-arrays and bytes in word planes.

Writing N records column by column into a structured array costs one strided pass over
all N rows per field, about 5 ns a row each whatever the field's size; an Entity State
PDU has about twenty fields. Here every record is instead seen as ``itemsize / 8``
big-endian 64-bit words. Encoding ORs each field, shifted into place, into a contiguous
row of words per word position (a "plane"), all with whole-array integer operations,
then transposes the planes into records once; decoding is the reverse. The plan is
compiled from the same structured dtype that documents the wire layout, so the dtype
stays the one statement of where every field lies.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

_WORD = 8
#: Rows per transposition step: 512 records (72 KiB for an ESPDU) stay in cache, which
#: makes the transposition of a whole block several times faster than one numpy copy.
_BLOCK_ROWS = 512
#: Rows per pass over the elements: the planes of 16,384 records (2.4 MiB for an ESPDU)
#: stay in the outer caches while all fields are shifted in or out, instead of every field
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

    @property
    def first_word(self) -> int:
        return self.offset // _WORD

    @property
    def words(self) -> int:
        return -(-(self.offset % _WORD + self.size) // _WORD)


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
        for name in dtype.names:
            field_dtype, offset = dtype.fields[name][:2]
            self._add(name, field_dtype, offset)

    def _add(self, name: str, field_dtype: np.dtype, offset: int) -> None:
        if field_dtype.names:  # a nested record: its parts become the column's items
            parts = [field_dtype.fields[p][:2] for p in field_dtype.names]
            self.shapes[name] = (len(parts),)
            self.native[name] = np.dtype(np.int32)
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
        shift = (_WORD - within - dtype.itemsize) * 8
        element = _Element(column, index, offset // _WORD, shift, dtype.itemsize, dtype.kind)
        self.elements.append(element)

    def encode(self, columns: Mapping[str, np.ndarray | int], n: int) -> bytes:
        """Records from columns: arrays of ``n`` rows, or one integer for a constant field."""
        constants = [0] * self.n_words
        arrays: list[tuple[_Element, np.ndarray]] = []
        for el in self.elements:
            value = columns[el.column]
            if isinstance(value, int | np.integer):
                item = int(value)
                constants[el.word] |= (item & ((1 << (8 * el.size)) - 1)) << el.shift
            else:
                arrays.append((el, _as_bits(value if el.index is None else value[:, el.index], el)))
        raws = [
            (run, np.ascontiguousarray(columns[run.column]).view(np.uint8).reshape(n, run.size))
            for run in self.byte_runs
        ]
        records = np.empty((n, self.n_words), ">u8")
        planes = np.empty((self.n_words, _CHUNK_ROWS), np.uint64)
        scratch = np.empty(_CHUNK_ROWS, np.uint64)
        for start in range(0, n, _CHUNK_ROWS):
            stop = min(start + _CHUNK_ROWS, n)
            chunk = planes[:, : stop - start]
            for word, constant in enumerate(constants):
                chunk[word] = constant
            spare = scratch[: stop - start]
            for el, bits in arrays:
                plane = chunk[el.word]
                if el.shift:
                    np.left_shift(bits[start:stop], np.uint64(el.shift), out=spare, dtype=np.uint64)
                    np.bitwise_or(plane, spare, out=plane)
                else:
                    np.bitwise_or(plane, bits[start:stop], out=plane, dtype=np.uint64)
            for run, raw in raws:
                self._or_bytes(chunk, run, raw[start:stop])
            _planes_to_records(records[start:stop], chunk)
        return records.tobytes()

    @staticmethod
    def _or_bytes(chunk: np.ndarray, run: _ByteRun, raw: np.ndarray) -> None:
        padded = np.zeros((len(raw), run.words * _WORD), np.uint8)
        start = run.offset % _WORD
        padded[:, start : start + run.size] = raw
        words = padded.view(">u8")
        for i in range(run.words):
            chunk[run.first_word + i] |= words[:, i]

    def decode(self, block: bytes | memoryview) -> dict[str, np.ndarray]:
        """Native-endian columns of every field; multi-item columns come column-major."""
        records = np.frombuffer(block, ">u8").reshape(-1, self.n_words)
        n = len(records)
        out = {
            name: np.empty((n, *shape), self.native[name], order="F")
            for name, shape in self.shapes.items()
            if self.native[name].kind not in "SV"
        }
        targets = [
            (el, out[el.column] if el.index is None else out[el.column][:, el.index])
            for el in self.elements
        ]
        planes = np.empty((self.n_words, _CHUNK_ROWS), np.uint64)
        scratch = np.empty(_CHUNK_ROWS, np.uint64)
        for start in range(0, n, _CHUNK_ROWS):
            stop = min(start + _CHUNK_ROWS, n)
            chunk = planes[:, : stop - start]
            _records_to_planes(chunk, records[start:stop])
            spare = scratch[: stop - start]
            for el, column in targets:
                target = column[start:stop]
                bits = chunk[el.word]
                if el.shift:
                    bits = np.right_shift(bits, np.uint64(el.shift), out=spare)
                if target.dtype.itemsize == el.size:
                    # same width: reinterpret the target as unsigned; the cast keeps low bytes
                    np.copyto(target.view(_UNSIGNED[el.size]), bits, casting="unsafe")
                else:  # a wider integer column: the element's bits alone, sign-extended
                    narrow = bits.astype(_UNSIGNED[el.size])
                    np.copyto(target, narrow.view(_SIGNED[el.size]) if el.kind == "i" else narrow)
        raw = records.view(np.uint8).reshape(n, self.dtype.itemsize)
        for run in self.byte_runs:
            data = np.ascontiguousarray(raw[:, run.offset : run.offset + run.size])
            out[run.column] = data.view(self.native[run.column]).reshape(n)
        return out


def _planes_to_records(records: np.ndarray, planes: np.ndarray) -> None:
    """``records[...] = planes.T`` in row blocks small enough to stay in cache."""
    for start in range(0, len(records), _BLOCK_ROWS):
        records[start : start + _BLOCK_ROWS] = planes[:, start : start + _BLOCK_ROWS].T


def _records_to_planes(planes: np.ndarray, records: np.ndarray) -> None:
    """``planes[...] = records.T`` in row blocks small enough to stay in cache."""
    for start in range(0, len(records), _BLOCK_ROWS):
        planes[:, start : start + _BLOCK_ROWS] = records[start : start + _BLOCK_ROWS].T


_UNSIGNED = {1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint64}
_SIGNED = {1: np.int8, 2: np.int16, 4: np.int32, 8: np.int64}
_FLOAT = {4: np.float32, 8: np.float64}


def _as_bits(values: np.ndarray, el: _Element) -> np.ndarray:
    """The element's wire bits as unsigned integers (floats by their IEEE bit pattern)."""
    if el.kind == "f":
        return values.astype(_FLOAT[el.size], copy=False).view(_UNSIGNED[el.size])
    if el.kind == "i":
        return values.astype(_SIGNED[el.size], copy=False).view(_UNSIGNED[el.size])
    return values.astype(_UNSIGNED[el.size], copy=False)

"""The ``.dvr`` session file: a recorded dve session (docs/SESSION_FILE_FORMAT.md).

Sans-I/O: bytes in, records out (any buffer works, an ``mmap`` included) and records in,
bytes out; the recorder and the replayer do the file I/O. The layout is built for two
things: a writer killed at any instant leaves a file that reads up to its last complete
chunk, and a reader never looks at one record at a time on its hot path.

A file is a header (format version, exercise, group plan, world hash, start time and the
start-state world snapshot), then chunks, each framed with a length and a CRC32: record
chunks hold received datagrams as struct-of-arrays columns (receive time, source, group
and port, flags, length) followed by the datagrams' bytes, exactly as received; index
chunks list the record chunks written so far (time range → offset). A closed file ends
with a trailer pointing at its final index, so opening it is O(1); any other file is
walked, chunk by chunk, checking every CRC, and a damaged chunk is reported and skipped
(the walk resynchronises on the next chunk magic whose CRC holds).
"""

from __future__ import annotations

import array
import ipaddress
import struct
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from dve.protocol.batch import ESPDU_SIZE
from dve.protocol.bundle import unbundle
from dve.protocol.codec import decode
from dve.protocol.errors import ProtocolError
from dve.protocol.event_datagram import tagged_events
from dve.protocol.extension import DEFAULT_ROOM_POOL, EXTENSION_FAMILY, EventSequencePdu, GroupPlan
from dve.protocol.header import PduType
from dve.protocol.pdus import RemoveEntityPdu
from dve.protocol.session.keys import entity_key, entity_keys, owner_rows
from dve.protocol.session.ownership import is_announce, released_to_server

FILE_MAGIC = b"DVRSESS\x00"
FORMAT_VERSION = 1
CHUNK_MAGIC = b"DVRC"
TRAILER_MAGIC = b"DVRE"
KIND_RECORDS = 1
KIND_INDEX = 2
#: Record flag: the datagram came by unicast to the recorder (not from a multicast group).
FLAG_UNICAST = 1

_FILE_HEAD = struct.Struct("<8sHII")  # magic, version, header length, header CRC32
_CHUNK_HEAD = struct.Struct("<4sB3sII")  # magic, kind, zero padding, body length, body CRC32
_COUNT = struct.Struct("<I4x")
_TRAILER = struct.Struct("<4sQI")  # magic, final index offset, CRC32 of magic + offset
CHUNK_HEAD_SIZE = _CHUNK_HEAD.size
TRAILER_SIZE = _TRAILER.size
#: Bodies above this are damage, not chunks (a writer flushes long before).
MAX_CHUNK_BODY = 256 << 20
#: The record columns of a record chunk, in file order (little-endian).
RECORD_COLUMNS: tuple[tuple[str, str], ...] = (
    ("time_ns", "<u8"),
    ("src_addr", "<u4"),
    ("dst_addr", "<u4"),
    ("src_port", "<u2"),
    ("dst_port", "<u2"),
    ("length", "<u2"),
    ("flags", "u1"),
)
#: Column bytes of one record (its datagram's bytes come on top).
RECORD_BYTES = sum(np.dtype(code).itemsize for _, code in RECORD_COLUMNS)
INDEX_DTYPE = np.dtype(
    [("first_ns", "<u8"), ("last_ns", "<u8"), ("offset", "<u8"), ("count", "<u4")]
)
_ESPDU = int(PduType.ENTITY_STATE)


class SessionFileError(Exception):
    """Base class: a session file that cannot be read or written as asked."""


class NotASessionFile(SessionFileError):
    """The bytes do not start with the .dvr magic."""


class UnsupportedVersion(SessionFileError):
    """A format version this build does not read."""


class DamagedHeader(SessionFileError):
    """The file header is truncated, fails its CRC or does not decode."""


class DamagedChunk(SessionFileError):
    """A chunk that is truncated or fails its CRC; ``offset`` is where it starts."""

    def __init__(self, offset: int, message: str) -> None:
        super().__init__(f"{message} (chunk at byte offset {offset})")
        self.offset = offset


class RecordError(SessionFileError):
    """A record that cannot be stored (empty or longer than 65535 bytes)."""


# --------------------------------------------------------------------------- header


@dataclass(frozen=True)
class StartState:
    """The world when recording began, as the late-join snapshot gave it."""

    simulation_time: float
    channels: dict[int, int]
    #: (k, 5) int64 rows: site, application, entity, owner site, owner application.
    owners: np.ndarray
    #: Back-to-back 144-byte Entity State PDUs, one per entity.
    states: bytes

    @property
    def entities(self) -> int:
        return len(self.states) // ESPDU_SIZE


@dataclass(frozen=True)
class SessionHeader:
    """What a session file says about itself before its first record."""

    exercise: int
    group_plan: GroupPlan
    world_hash: str
    #: Wall-clock start (nanoseconds since the epoch); record times count from here.
    start_time_ns: int
    session_group: str = "239.255.0.1"
    session_port: int = 3000
    #: The room pool (CIDR); a decoded header's ``group_plan`` carries it too, so a replay's
    #: Welcome names the pool the recording's rooms were published on.
    room_pool: str = DEFAULT_ROOM_POOL
    start_state: StartState | None = None
    #: Where the recording came from (the server's control address), free text.
    source: str = ""
    #: 0 for a whole recording, 1, 2, ... for the parts of a rotated one.
    part: int = 0
    version: int = FORMAT_VERSION

    @property
    def start_time(self) -> float:
        return self.start_time_ns / 1e9


def encode_header(header: SessionHeader) -> bytes:
    """The file's first bytes: magic, version, length, CRC32 and the msgpack body."""
    plan = header.group_plan
    body: dict[str, Any] = {
        "exercise": header.exercise,
        "group_plan": [plan.cell_size, plan.group_base, plan.group_count, plan.port],
        "world_hash": header.world_hash,
        "start_time_ns": header.start_time_ns,
        "session_group": header.session_group,
        "session_port": header.session_port,
        "room_pool": header.room_pool,
        "source": header.source,
        "part": header.part,
        "start_state": None,
    }
    state = header.start_state
    if state is not None:
        body["start_state"] = {
            "simulation_time": state.simulation_time,
            "channels": {int(k): int(v) for k, v in state.channels.items()},
            "owners": np.asarray(state.owners, np.int64).reshape(-1, 5).tolist(),
            "states": bytes(state.states),
        }
    packed = msgpack.packb(body, use_bin_type=True)
    return _FILE_HEAD.pack(FILE_MAGIC, header.version, len(packed), zlib.crc32(packed)) + packed


def decode_header(data: Any) -> tuple[SessionHeader, int]:
    """The header and the offset of the first chunk after it."""
    view = memoryview(data)
    if len(view) < len(FILE_MAGIC) or bytes(view[: len(FILE_MAGIC)]) != FILE_MAGIC:
        raise NotASessionFile(f"not a dve session file: magic {bytes(view[:8]).hex() or '(empty)'}")
    if len(view) < _FILE_HEAD.size:
        raise DamagedHeader(f"file header truncated: {len(view)} of {_FILE_HEAD.size} bytes")
    _, version, length, crc = _FILE_HEAD.unpack_from(view)
    if version != FORMAT_VERSION:
        raise UnsupportedVersion(
            f"session file version {version}, this build reads {FORMAT_VERSION}"
        )
    end = _FILE_HEAD.size + length
    if end > len(view):
        raise DamagedHeader(f"file header of {length} bytes runs past the end ({len(view)} bytes)")
    packed = view[_FILE_HEAD.size : end]
    if zlib.crc32(packed) != crc:
        raise DamagedHeader("file header fails its CRC32")
    try:
        body = msgpack.unpackb(packed, raw=False, strict_map_key=False)
        cell_size, base, count, port = body["group_plan"]
        state = body["start_state"]
        rooms = ipaddress.IPv4Network(str(body["room_pool"]))
        header = SessionHeader(
            exercise=int(body["exercise"]),
            group_plan=GroupPlan(float(cell_size), str(base), int(count), int(port),
                                 str(rooms), rooms.num_addresses),
            world_hash=str(body["world_hash"]),
            start_time_ns=int(body["start_time_ns"]),
            session_group=str(body["session_group"]),
            session_port=int(body["session_port"]),
            room_pool=str(body["room_pool"]),
            start_state=None
            if state is None
            else StartState(
                simulation_time=float(state["simulation_time"]),
                channels={int(k): int(v) for k, v in state["channels"].items()},
                owners=np.asarray(state["owners"], np.int64).reshape(-1, 5),
                states=bytes(state["states"]),
            ),
            source=str(body["source"]),
            part=int(body["part"]),
        )
    except (
        ValueError,
        TypeError,
        KeyError,
        AttributeError,
        msgpack.ExtraData,
        msgpack.FormatError,
        msgpack.StackError,
    ) as exc:
        raise DamagedHeader(f"file header does not decode: {exc!r}") from exc
    return header, end


# --------------------------------------------------------------------------- chunks


@dataclass
class RecordChunk:
    """The records of one chunk as columns; ``payload`` holds their bytes back to back."""

    time_ns: np.ndarray  # (n,) uint64, nanoseconds since the header's start time
    src_addr: np.ndarray  # (n,) uint32 IPv4
    dst_addr: np.ndarray  # (n,) uint32 IPv4 (the group, or the recorder for unicast)
    src_port: np.ndarray  # (n,) uint16
    dst_port: np.ndarray  # (n,) uint16
    length: np.ndarray  # (n,) uint16 datagram bytes
    flags: np.ndarray  # (n,) uint8 (FLAG_UNICAST)
    payload: np.ndarray  # (sum(length),) uint8

    def __len__(self) -> int:
        return len(self.time_ns)

    @property
    def starts(self) -> np.ndarray:
        """Offset of each record's datagram in ``payload``."""
        ends = np.cumsum(self.length, dtype=np.int64)
        return ends - self.length.astype(np.int64)

    def datagram(self, i: int) -> bytes:
        start = int(self.starts[i])
        return self.payload[start : start + int(self.length[i])].tobytes()

    def take(self, rows: np.ndarray) -> RecordChunk:
        """The chunk of the selected records (index array or mask), payload gathered."""
        rows = np.flatnonzero(rows) if np.asarray(rows).dtype == bool else np.asarray(rows)
        starts, lengths = self.starts[rows], self.length[rows].astype(np.int64)
        picked = gather(self.payload, starts, lengths)
        columns = {name: getattr(self, name)[rows] for name, _ in RECORD_COLUMNS}
        return RecordChunk(**columns, payload=picked)


def gather(payload: np.ndarray, starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """The byte ranges ``[start, start + length)`` of ``payload``, concatenated (writable).

    One slice per range joined by the C loop of ``bytes.join``: for datagram-sized ranges
    that is several times faster than a per-byte index array.
    """
    raw = memoryview(np.ascontiguousarray(payload, np.uint8))
    joined = bytearray().join(
        [raw[a : a + n] for a, n in zip(starts.tolist(), lengths.tolist(), strict=True)]
    )
    return np.frombuffer(joined, np.uint8)


def _frame(kind: int, body: bytes) -> bytes:
    return _CHUNK_HEAD.pack(CHUNK_MAGIC, kind, b"", len(body), zlib.crc32(body)) + body


def encode_record_chunk(chunk: RecordChunk) -> bytes:
    """A framed record chunk (whole columns at once: no Python loop over records)."""
    n = len(chunk)
    if n and (int(chunk.length.min()) == 0):
        raise RecordError("an empty datagram cannot be recorded")
    if len(chunk.payload) != int(chunk.length.sum(dtype=np.int64)):
        raise RecordError(
            f"payload of {len(chunk.payload)} bytes, lengths add up to "
            f"{int(chunk.length.sum(dtype=np.int64))}"
        )
    parts = [_COUNT.pack(n)]
    parts += [
        np.ascontiguousarray(getattr(chunk, name), code).tobytes() for name, code in RECORD_COLUMNS
    ]
    parts.append(np.ascontiguousarray(chunk.payload, np.uint8).tobytes())
    return _frame(KIND_RECORDS, b"".join(parts))


def decode_record_body(body: Any) -> RecordChunk:
    """Columns of a record chunk's (CRC-checked) body; raises ValueError if inconsistent."""
    view = memoryview(body)
    (n,) = _COUNT.unpack_from(view)
    pos = _COUNT.size
    columns: dict[str, np.ndarray] = {}
    if len(view) < pos + n * RECORD_BYTES:
        raise ValueError(f"{n} records do not fit a body of {len(view)} bytes")
    for name, code in RECORD_COLUMNS:
        dtype = np.dtype(code)
        columns[name] = np.frombuffer(view, dtype, n, pos)
        pos += n * dtype.itemsize
    payload = np.frombuffer(view, np.uint8, len(view) - pos, pos)
    if int(columns["length"].sum(dtype=np.int64)) != len(payload):
        raise ValueError("record lengths do not add up to the chunk's payload")
    return RecordChunk(**columns, payload=payload)


def encode_index(entries: np.ndarray) -> bytes:
    """A framed index chunk: one INDEX_DTYPE row per record chunk."""
    entries = np.ascontiguousarray(entries, INDEX_DTYPE)
    return _frame(KIND_INDEX, _COUNT.pack(len(entries)) + entries.tobytes())


def decode_index_body(body: Any) -> np.ndarray:
    view = memoryview(body)
    (n,) = _COUNT.unpack_from(view)
    if len(view) != _COUNT.size + n * INDEX_DTYPE.itemsize:
        raise ValueError(f"index of {n} entries does not fill {len(view)} bytes")
    return np.frombuffer(view, INDEX_DTYPE, n, _COUNT.size)


def encode_trailer(index_offset: int) -> bytes:
    head = TRAILER_MAGIC + struct.pack("<Q", index_offset)
    return _TRAILER.pack(TRAILER_MAGIC, index_offset, zlib.crc32(head))


def read_chunk(data: Any, offset: int, kind: int = KIND_RECORDS) -> memoryview:
    """The CRC-checked body of the chunk at ``offset``; DamagedChunk if it is not whole."""
    view = memoryview(data)
    if offset + CHUNK_HEAD_SIZE > len(view):
        raise DamagedChunk(offset, "chunk header cut short")
    magic, found, pad, length, crc = _CHUNK_HEAD.unpack_from(view, offset)
    if magic != CHUNK_MAGIC or pad != b"\0\0\0":
        raise DamagedChunk(offset, f"bad chunk magic {magic.hex()} or padding {pad.hex()}")
    if found != kind:
        raise DamagedChunk(offset, f"chunk kind {found}, expected {kind}")
    end = offset + CHUNK_HEAD_SIZE + length
    if length > MAX_CHUNK_BODY or end > len(view):
        raise DamagedChunk(offset, f"chunk of {length} bytes runs past the end of the file")
    body = view[offset + CHUNK_HEAD_SIZE : end]
    if zlib.crc32(body) != crc:
        raise DamagedChunk(offset, "chunk fails its CRC32")
    return body


def load_records(data: Any, offset: int) -> RecordChunk:
    """The record chunk at ``offset`` (CRC checked); DamagedChunk if it is not readable."""
    body = read_chunk(data, offset, KIND_RECORDS)
    try:
        return decode_record_body(body)
    except (ValueError, struct.error) as exc:
        raise DamagedChunk(offset, f"record chunk does not decode: {exc}") from exc


# --------------------------------------------------------------------------- scanning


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
    magic, kind, _, _, _ = _CHUNK_HEAD.unpack_from(view, pos)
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
    magic, offset, crc = _TRAILER.unpack_from(view, len(view) - TRAILER_SIZE)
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


# --------------------------------------------------------------------------- writing


class SessionEncoder:
    """Turns records into file bytes and keeps the index (the caller writes the bytes).

    ``written`` counts the bytes handed out so far; a caller that could not write some of
    them truncates the file back to :attr:`committed`, the end of the last whole chunk.
    """

    def __init__(self) -> None:
        self.header: SessionHeader | None = None
        self.entries: list[tuple[int, int, int, int]] = []
        self.written = 0
        self.committed = 0
        self.records = 0
        self._columns = {name: array.array(_ARRAY_CODES[code]) for name, code in RECORD_COLUMNS}
        self._payload: list[bytes] = []
        self.pending_bytes = 0

    def start(self, header: SessionHeader) -> bytes:
        """The file header; records added before it are kept for the first chunk."""
        self.header = header
        data = encode_header(header)
        self._advance(data)
        return data

    def add(
        self,
        time_ns: int,
        src_addr: int,
        src_port: int,
        dst_addr: int,
        dst_port: int,
        payload: bytes,
        flags: int = 0,
    ) -> None:
        """Buffer one received datagram for the next chunk."""
        size = len(payload)
        if not 0 < size <= 0xFFFF:
            raise RecordError(f"a datagram of {size} bytes cannot be recorded (1..65535)")
        columns = self._columns
        columns["time_ns"].append(max(0, time_ns))
        columns["src_addr"].append(src_addr)
        columns["dst_addr"].append(dst_addr)
        columns["src_port"].append(src_port)
        columns["dst_port"].append(dst_port)
        columns["length"].append(size)
        columns["flags"].append(flags)
        self._payload.append(payload)
        self.pending_bytes += size + RECORD_BYTES

    @property
    def pending(self) -> int:
        return len(self._payload)

    def drop_newest(self) -> int:
        """Forget the newest buffered record (a size bound the caller cannot keep);
        the bytes it would have taken."""
        payload = self._payload.pop()
        for column in self._columns.values():
            column.pop()
        self.pending_bytes -= len(payload) + RECORD_BYTES
        return len(payload) + RECORD_BYTES

    def flush(self) -> bytes:
        """The buffered records as one chunk (b"" when there are none)."""
        if not self._payload:
            return b""
        columns = {name: np.frombuffer(self._columns[name], code) for name, code in RECORD_COLUMNS}
        payload = np.frombuffer(b"".join(self._payload), np.uint8)
        data = self.chunk(RecordChunk(**columns, payload=payload))
        self._columns = {name: array.array(_ARRAY_CODES[code]) for name, code in RECORD_COLUMNS}
        self._payload = []
        self.pending_bytes = 0
        return data

    def chunk(self, records: RecordChunk) -> bytes:
        """A whole chunk of records given as columns (the synthetic-session fast path)."""
        if not len(records):
            return b""
        if (np.diff(records.time_ns.astype(np.int64)) < 0).any():  # several sockets
            records = records.take(np.argsort(records.time_ns, kind="stable"))
        data = encode_record_chunk(records)
        self.entries.append(
            (int(records.time_ns.min()), int(records.time_ns.max()), self.written, len(records))
        )
        self.records += len(records)
        self._advance(data)
        return data

    def index(self) -> bytes:
        """An index chunk of every record chunk so far (written periodically)."""
        data = encode_index(self._entries())
        self._advance(data)
        return data

    def close(self) -> bytes:
        """Pending records, the final index and the trailer."""
        data = self.flush()
        index_offset = self.written
        final = self.index() + encode_trailer(index_offset)
        self.written += TRAILER_SIZE
        self.committed = self.written
        return data + final

    def _entries(self) -> np.ndarray:
        return np.array(self.entries, INDEX_DTYPE) if self.entries else np.zeros(0, INDEX_DTYPE)

    def _advance(self, data: bytes) -> None:
        self.written += len(data)
        self.committed = self.written


_ARRAY_CODES = {"<u8": "Q", "<u4": "I", "<u2": "H", "u1": "B"}
assert all(array.array(c).itemsize == np.dtype(k).itemsize for k, c in _ARRAY_CODES.items())


# --------------------------------------------------------------------------- PDUs in records


@dataclass(frozen=True)
class PduIndex:
    """Where each PDU of a chunk's datagrams lies (from the DIS length fields).

    ``record`` is the datagram each PDU belongs to, ``start`` its offset in the payload.
    Datagrams whose lengths do not add up exactly are not DIS bundles: they have no PDUs
    here and ``valid`` is False for them, so they pass through untouched.
    """

    record: np.ndarray  # (m,) int64
    start: np.ndarray  # (m,) int64
    length: np.ndarray  # (m,) int64
    valid: np.ndarray  # (n,) bool per record

    def types(self, payload: np.ndarray) -> np.ndarray:
        return payload[self.start + 2]

    def families(self, payload: np.ndarray) -> np.ndarray:
        return payload[self.start + 3]


def index_pdus(chunk: RecordChunk, max_parts: int = 512) -> PduIndex:
    """Walk the length fields of every datagram at once: one numpy pass per PDU position.

    The loop runs over the position of a PDU within its datagram (a bundle holds a few
    dozen at most), never over records. A chunk of nothing but 144-byte PDUs (what the
    server's Entity State bundles are) is recognised in one step.
    """
    fixed = _fixed_size_bundles(chunk)
    if fixed is not None:
        return fixed
    payload = chunk.payload
    n = len(chunk)
    starts = chunk.starts
    ends = starts + chunk.length.astype(np.int64)
    valid = np.ones(n, bool)
    records, offsets, lengths = [], [], []
    active = np.arange(n)
    pos = starts.copy()
    for _ in range(max_parts):
        if not len(active):
            break
        here = pos[active]
        room = ends[active] - here
        ok = room >= 12
        bad = active[~ok]
        valid[bad] = False
        active, here, room = active[ok], here[ok], room[ok]
        size = (payload[here + 8].astype(np.int64) << 8) | payload[here + 9]
        fits = (size >= 12) & (size <= room)
        valid[active[~fits]] = False
        active, here, size = active[fits], here[fits], size[fits]
        records.append(active)
        offsets.append(here)
        lengths.append(size)
        pos[active] = here + size
        active = active[pos[active] < ends[active]]
    valid[active] = False  # more parts than max_parts: not a bundle we trust
    if not records:
        empty = np.zeros(0, np.int64)
        return PduIndex(empty, empty, empty, valid)
    record = np.concatenate(records)
    start = np.concatenate(offsets)
    length = np.concatenate(lengths)
    keep = valid[record]
    order = np.argsort(start[keep], kind="stable")  # payload order is record order
    return PduIndex(record[keep][order], start[keep][order], length[keep][order], valid)


def _fixed_size_bundles(chunk: RecordChunk) -> PduIndex | None:
    """The PDU index when every datagram is whole 144-byte PDUs, else None.

    Records are contiguous and each a multiple of 144 bytes long, so the payload tiles
    into 144-byte rows that never straddle two datagrams; if every row's length field
    says 144, walking the length fields would find exactly these rows.
    """
    payload, n = chunk.payload, len(chunk)
    if not n or len(payload) % ESPDU_SIZE or (chunk.length % ESPDU_SIZE).any():
        return None
    rows = payload.reshape(-1, ESPDU_SIZE)
    if not ((rows[:, 8] == 0) & (rows[:, 9] == ESPDU_SIZE)).all():
        return None
    count = len(rows)
    return PduIndex(
        np.repeat(np.arange(n), chunk.length // ESPDU_SIZE),
        np.arange(0, count * ESPDU_SIZE, ESPDU_SIZE),
        np.full(count, ESPDU_SIZE, np.int64),
        np.ones(n, bool),
    )


def byte_columns(payload: np.ndarray, starts: np.ndarray, width: int) -> np.ndarray:
    """(m, width) bytes of ``payload`` at each start (a gather, no Python loop)."""
    return payload[starts[:, None] + np.arange(width)]


def espdu_rows(payload: np.ndarray, starts: np.ndarray, columns: slice = slice(None)
               ) -> np.ndarray:
    """Bytes ``columns`` of the 144-byte PDUs at ``starts``: rows of a (k, 144) view of the
    payload when every start is a multiple of 144 (the usual case), a gather otherwise."""
    if len(payload) % ESPDU_SIZE == 0 and not (starts % ESPDU_SIZE).any():
        return payload.reshape(-1, ESPDU_SIZE)[starts // ESPDU_SIZE, columns]
    first, stop, _ = columns.indices(ESPDU_SIZE)
    return byte_columns(payload, starts + first, stop - first)


def entity_state_starts(
    chunk: RecordChunk, pdus: PduIndex | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fixed-size (144-byte) Entity State PDUs of a chunk: packed entity keys, their
    offsets in the payload and the record each came from, in receive order."""
    pdus = index_pdus(chunk) if pdus is None else pdus
    payload = chunk.payload
    pick = (pdus.types(payload) == _ESPDU) & (pdus.length == ESPDU_SIZE)
    # and a Length field that says so: a lenient index (a capture's PDU whose Length
    # field its layout contradicts) never puts a row in a snapshot that clients reject
    pick &= (payload[pdus.start + 8] == 0) & (payload[pdus.start + 9] == ESPDU_SIZE)
    starts = pdus.start[pick]
    ids = espdu_rows(payload, starts, slice(12, 18))
    return packed_entity_keys(ids, 0), starts, pdus.record[pick]


def entity_state_rows(
    chunk: RecordChunk, pdus: PduIndex | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Like :func:`entity_state_starts` with each PDU's (m, 144) bytes instead of offsets."""
    keys, starts, records = entity_state_starts(chunk, pdus)
    return keys, espdu_rows(chunk.payload, starts), records


def latest_rows(
    payload: np.ndarray, keys: np.ndarray, starts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The last PDU of each key (sorted keys, (k, 144) bytes): only those are gathered."""
    unique, first = np.unique(keys[::-1], return_index=True)
    picked = starts[len(keys) - 1 - first]
    return unique, espdu_rows(payload, picked)


def event_records(chunk: RecordChunk, pdus: PduIndex | None = None) -> np.ndarray:
    """Records holding an EventSequence (sequenced event datagrams, in either layout of
    :mod:`dve.protocol.event_datagram`), sorted, each once."""
    pdus = index_pdus(chunk) if pdus is None else pdus
    payload = chunk.payload
    tagged = (pdus.types(payload) == EventSequencePdu.PDU_TYPE) & (
        pdus.families(payload) == EXTENSION_FAMILY
    )
    return np.unique(pdus.record[tagged])


def ipv4_int(address: str) -> int:
    return int(ipaddress.IPv4Address(address))


def ipv4_str(value: int) -> str:
    return str(ipaddress.IPv4Address(int(value)))


def chunk_from_datagrams(
    items: Iterable[tuple[int, int, int, int, int, bytes, int]],
) -> RecordChunk:
    """A chunk from (time_ns, src_addr, src_port, dst_addr, dst_port, payload, flags)."""
    rows = list(items)
    payload = b"".join(r[5] for r in rows)
    return RecordChunk(
        time_ns=np.array([r[0] for r in rows], np.uint64),
        src_addr=np.array([r[1] for r in rows], np.uint32),
        dst_addr=np.array([r[3] for r in rows], np.uint32),
        src_port=np.array([r[2] for r in rows], np.uint16),
        dst_port=np.array([r[4] for r in rows], np.uint16),
        length=np.array([len(r[5]) for r in rows], np.uint16),
        flags=np.array([r[6] for r in rows], np.uint8),
        payload=np.frombuffer(payload, np.uint8).copy(),
    )


# --------------------------------------------------------------------------- state at a time


#: Entity State rows a SessionState collects before it merges them into its table.
MERGE_ROWS = 65536


class SessionState:
    """What a late joiner needs at some point of a session: each entity's latest Entity
    State PDU, the last sequence per event channel and the owners.

    Entity State rows are collected per chunk and merged lazily (one sort when someone asks),
    so following a session costs a gather per chunk, not a dictionary update per PDU.
    """

    def __init__(self, start: StartState | None = None) -> None:
        self.keys = np.zeros(0, np.int64)
        self.rows = np.zeros((0, ESPDU_SIZE), np.uint8)
        self.channels: dict[int, int] = {}
        #: entity key -> (owner site, owner application)
        self.owners: dict[int, tuple[int, int]] = {}
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending_rows = 0
        if start is not None:
            rows = np.frombuffer(start.states, np.uint8).reshape(-1, ESPDU_SIZE)
            self.add_states(packed_entity_keys(rows), rows)
            self.channels.update(start.channels)
            owners = np.asarray(start.owners, np.int64).reshape(-1, 5)
            self.owners.update(zip(entity_keys(owners[:, :3]).tolist(),
                                   map(tuple, owners[:, 3:].tolist()), strict=True))

    def update(self, chunk: RecordChunk, pdus: PduIndex | None = None) -> None:
        """Follow the records of ``chunk`` (in order)."""
        pdus = index_pdus(chunk) if pdus is None else pdus
        keys, starts, _ = entity_state_starts(chunk, pdus)
        if len(keys):
            self.add_states(*latest_rows(chunk.payload, keys, starts))
        for record in event_records(chunk, pdus).tolist():
            self.apply_event(chunk.datagram(record))

    def add_states(self, keys: np.ndarray, rows: np.ndarray) -> None:
        """Entity State PDUs (packed keys, (m, 144) bytes), later ones winning."""
        if len(keys):
            self._pending.append((keys, rows))
            self._pending_rows += len(keys)
            if self._pending_rows > max(MERGE_ROWS, 2 * len(self.keys)):
                self._merge()  # bounded memory: a long replay nobody joins stays small

    def apply_event(self, datagram: bytes) -> tuple[int, int] | None:
        """Follow one event datagram (either layout); its (channel, sequence), or None for
        a datagram that is not one (malformed events pass through replays, ignored here)."""
        try:
            parts = unbundle(datagram)
            tagged = tagged_events(parts)
            if not tagged:
                return None
            at, tag_at = next(iter(tagged.items()))
            tag, event = decode(parts[tag_at]), decode(parts[at])
        except ProtocolError:
            return None
        assert isinstance(tag, EventSequencePdu)
        # the latest, not the highest: a restarted server counts from 1 again
        self.channels[tag.channel] = tag.sequence
        if isinstance(event, RemoveEntityPdu):
            self._merge()
            keep = self.keys != entity_key(event.receiving_id)
            self.keys, self.rows = self.keys[keep], self.rows[keep]
            self.owners.pop(entity_key(event.receiving_id), None)
        elif is_announce(event):
            entity = entity_key(event.transfer_entity_id)
            if released_to_server(event):
                self.owners.pop(entity, None)
            else:
                self.owners[entity] = (event.receiving_id.site, event.receiving_id.application)
        return tag.channel, tag.sequence

    def _merge(self) -> None:
        if not self._pending:
            return
        keys = np.concatenate([self.keys, *(k for k, _ in self._pending)])
        rows = np.concatenate([self.rows, *(r for _, r in self._pending)])
        self._pending = []
        self._pending_rows = 0
        # the last occurrence of each key wins: unique on the reversed arrays
        unique, first = np.unique(keys[::-1], return_index=True)
        self.keys = unique
        self.rows = rows[::-1][first]

    def entity_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """(keys, (k, 144) Entity State bytes) of every entity, sorted by key."""
        self._merge()
        return self.keys, self.rows

    def start_state(self, simulation_time: float) -> StartState:
        _, rows = self.entity_rows()
        return StartState(
            simulation_time,
            dict(self.channels),
            owner_rows(self.owners),
            rows.tobytes(),
        )


def packed_entity_keys(rows: np.ndarray, at: int = 12) -> np.ndarray:
    """Packed keys of the 6-byte entity ids at column ``at`` of byte rows."""
    return entity_keys(np.ascontiguousarray(rows[:, at : at + 6]).view(">u2"))

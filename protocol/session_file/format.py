"""The ``.dvr`` layout (docs/SESSION_FILE_FORMAT.md): header, framed record and index
chunks, trailer; their encoders and decoders and the writer's :class:`SessionEncoder`.

Sans-I/O: bytes in, records out (any buffer works, an ``mmap`` included) and records in,
bytes out. Record chunks hold received datagrams as struct-of-arrays columns (receive
time, source, group and port, flags, length) followed by the datagrams' bytes, exactly as
received, so a reader never looks at one record at a time on its hot path.
"""

from __future__ import annotations

import array
import ipaddress
import struct
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from dve.protocol.batch import entity_state_block_offsets
from dve.protocol.errors import LengthMismatch
from dve.protocol.extension import DEFAULT_ROOM_POOL, GroupPlan

FILE_MAGIC = b"DVRSESS\x00"
FORMAT_VERSION = 1
CHUNK_MAGIC = b"DVRC"
TRAILER_MAGIC = b"DVRE"
KIND_RECORDS = 1
KIND_INDEX = 2
#: Record flag: the datagram came by unicast to the recorder (not from a multicast group).
FLAG_UNICAST = 1

FILE_HEAD = struct.Struct("<8sHII")  # magic, version, header length, header CRC32
CHUNK_HEAD = struct.Struct("<4sB3sII")  # magic, kind, zero padding, body length, body CRC32
_COUNT = struct.Struct("<I4x")
TRAILER = struct.Struct("<4sQI")  # magic, final index offset, CRC32 of magic + offset
CHUNK_HEAD_SIZE = CHUNK_HEAD.size
TRAILER_SIZE = TRAILER.size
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
    #: Back-to-back Entity State PDUs, one per entity: 144 bytes, a tracked avatar's 176
    #: (its head's two Articulated Part records), as a late-join answer has them.
    states: bytes

    @property
    def entities(self) -> int:
        return len(entity_state_block_offsets(self.states)) - 1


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
    return FILE_HEAD.pack(FILE_MAGIC, header.version, len(packed), zlib.crc32(packed)) + packed


def decode_header(data: Any) -> tuple[SessionHeader, int]:
    """The header and the offset of the first chunk after it."""
    view = memoryview(data)
    if len(view) < len(FILE_MAGIC) or bytes(view[: len(FILE_MAGIC)]) != FILE_MAGIC:
        raise NotASessionFile(f"not a dve session file: magic {bytes(view[:8]).hex() or '(empty)'}")
    if len(view) < FILE_HEAD.size:
        raise DamagedHeader(f"file header truncated: {len(view)} of {FILE_HEAD.size} bytes")
    _, version, length, crc = FILE_HEAD.unpack_from(view)
    if version != FORMAT_VERSION:
        raise UnsupportedVersion(
            f"session file version {version}, this build reads {FORMAT_VERSION}"
        )
    end = FILE_HEAD.size + length
    if end > len(view):
        raise DamagedHeader(f"file header of {length} bytes runs past the end ({len(view)} bytes)")
    packed = view[FILE_HEAD.size : end]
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
        if header.start_state is not None:
            entity_state_block_offsets(header.start_state.states)  # whole PDUs, or damage
    except (
        LengthMismatch,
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
    return CHUNK_HEAD.pack(CHUNK_MAGIC, kind, b"", len(body), zlib.crc32(body)) + body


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
    return TRAILER.pack(TRAILER_MAGIC, index_offset, zlib.crc32(head))


def read_chunk(data: Any, offset: int, kind: int = KIND_RECORDS) -> memoryview:
    """The CRC-checked body of the chunk at ``offset``; DamagedChunk if it is not whole."""
    view = memoryview(data)
    if offset + CHUNK_HEAD_SIZE > len(view):
        raise DamagedChunk(offset, "chunk header cut short")
    magic, found, pad, length, crc = CHUNK_HEAD.unpack_from(view, offset)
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


# --------------------------------------------------------------------------- addresses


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


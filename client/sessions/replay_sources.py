"""Where a replay's records come from: a recorded session (``.dvr``) or a DIS capture.

A ``.dvr`` file is mmap'd and read a chunk at a time; a damaged chunk is skipped and
reported once, so a truncated or scribbled-on recording still replays what is left. A
pcap/pcapng capture (other software's traffic, read leniently) is read into memory as
chunks of the same layout. Both are told apart by their first bytes. What a recording
holds that must not go out again as it was (the live server's group trailers) is cut
here too, so the sender sees only datagrams fit to send.
"""

from __future__ import annotations

import mmap
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np

from dve.client.errors import ClientError
from dve.protocol.errors import CaptureError
from dve.protocol.extension import EXTENSION_FAMILY, AuthTrailerPdu, GroupPlan
from dve.protocol.group_auth import TRAILER_SIZE
from dve.protocol.pcap import is_capture, read_udp_payloads
from dve.protocol.session_file import (
    FILE_MAGIC,
    INDEX_DTYPE,
    DamagedChunk,
    PduIndex,
    RecordChunk,
    SessionFileError,
    SessionHeader,
    chunk_from_datagrams,
    gather,
    index_pdus,
    ipv4_int,
    load_records,
    scan,
)
from dve.protocol.transport import DIS_PORT, LOCAL_SCOPE

#: Records per in-memory chunk of a capture.
CAPTURE_CHUNK = 4096


class ReplayError(ClientError):
    """A source that cannot be replayed, or options that do not fit it."""


class SessionSource:
    """Record chunks of a ``.dvr`` file (mmap'd) or of a capture read into memory."""

    def __init__(self, header: SessionHeader, chunks: np.ndarray, warnings: list[str],
                 loader: Callable[[int], RecordChunk], name: str) -> None:
        self.header = header
        self.chunks = chunks
        self.warnings = warnings
        self._loader = loader
        self.name = name
        #: Chunks that failed their check (each reported once).
        self.damaged: set[int] = set()

    @property
    def duration_ns(self) -> int:
        return int(self.chunks["last_ns"].max()) if len(self.chunks) else 0

    def readable(self, i: int, warn: Callable[[str], None]) -> RecordChunk | None:
        """Chunk ``i``, or None (reported through ``warn`` the first time) if damaged."""
        try:
            return self._loader(i)
        except DamagedChunk as exc:
            if i not in self.damaged:
                self.damaged.add(i)
                warn(f"skipped damaged chunk: {exc}")
            return None

    def each(self, warn: Callable[[str], None]) -> Iterator[RecordChunk]:
        """Every readable chunk in time order."""
        for i in range(len(self.chunks)):
            chunk = self.readable(i, warn)
            if chunk is not None:
                yield chunk

    def chunk_at(self, time_ns: int) -> int:
        """The first chunk that may hold records at or after ``time_ns``."""
        return int(np.searchsorted(self.chunks["last_ns"], time_ns, side="left"))


def open_source(path: str | Path, port: int | None = None,
                session_group: str = "239.255.0.1") -> SessionSource:
    """A ``.dvr`` session or a pcap/pcapng capture (its UDP datagrams to ``port``,
    default 3000), told apart by their first bytes."""
    path = Path(path)
    try:
        with open(path, "rb") as handle:
            head = handle.read(16)
            if head.startswith(FILE_MAGIC):
                data = mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ)
                return _dvr_source(path, data)
    except OSError as exc:
        raise ReplayError(f"cannot read {path}: {exc.strerror}") from exc
    except SessionFileError as exc:
        raise ReplayError(f"{path}: {exc}") from exc
    if is_capture(head):
        return capture_source(path, DIS_PORT if port is None else port, session_group)
    raise ReplayError(f"{path} is neither a dve session (.dvr) nor a pcap/pcapng capture")


def _dvr_source(path: Path, data: mmap.mmap) -> SessionSource:
    found = scan(data)
    offsets = found.chunks["offset"].tolist()
    # scan sorts nothing: chunks are in file order, which is time order per writer
    order = np.argsort(found.chunks["first_ns"], kind="stable")
    chunks = found.chunks[order]
    offsets = [offsets[i] for i in order.tolist()]
    return SessionSource(found.header, chunks, found.warnings(),
                         lambda i: load_records(data, offsets[i]), str(path))


def capture_source(path: Path, port: int, session_group: str) -> SessionSource:
    """A capture's UDP datagrams to ``port`` as in-memory chunks; destinations outside
    239.255.0.0/16 (unicast captures, other scopes) go to the session group."""
    try:
        result = read_udp_payloads(path.read_bytes())
    except CaptureError as exc:
        raise ReplayError(f"{path}: {exc}") from exc
    except OSError as exc:
        raise ReplayError(f"cannot read {path}: {exc.strerror}") from exc
    picked = [r for r in result.records
              if r.dst_port == port and r.payload and ":" not in r.src and ":" not in r.dst]
    if not picked:
        raise ReplayError(f"{path}: no IPv4 UDP datagrams to port {port} (try --port)")
    warnings = [f"capture damaged: {result.error}"] if result.error else []
    stamps = [r.timestamp for r in picked if r.timestamp is not None]
    first = min(stamps) if stamps else 0.0
    group = ipv4_int(session_group)
    rows = []
    last = 0
    for r in picked:
        t_ns = round((r.timestamp - first) * 1e9) if r.timestamp is not None else last
        last = t_ns
        dst = ipv4_int(r.dst)
        if not _in_scope(dst):
            dst = group
        rows.append((t_ns, ipv4_int(r.src), r.src_port, dst, DIS_PORT, r.payload[:65535], 0))
    rows.sort(key=lambda row: row[0])
    chunks = [chunk_from_datagrams(rows[i:i + CAPTURE_CHUNK])
              for i in range(0, len(rows), CAPTURE_CHUNK)]
    index = np.array([(int(c.time_ns[0]), int(c.time_ns[-1]), 0, len(c)) for c in chunks],
                     INDEX_DTYPE)
    header = SessionHeader(exercise=1, group_plan=GroupPlan(25.0, "239.255.1.0/24", 256,
                                                            DIS_PORT),
                           world_hash="", start_time_ns=round(first * 1e9),
                           session_group=session_group, source=str(path))
    return SessionSource(header, index, warnings, chunks.__getitem__, str(path))


def _in_scope(address: int) -> bool:
    """Inside 239.255.0.0/16, where dve's groups live (and where replays may send)."""
    return address >> 16 == int(LOCAL_SCOPE.network_address) >> 16



def without_group_trailers(chunk: RecordChunk, pdus: PduIndex) -> tuple[RecordChunk, PduIndex]:
    """The chunk with the multicast group trailers cut off (records that held nothing else
    dropped). A recording keeps the live server's trailers, which no longer verify once
    replayed (the DIS timestamps are rewritten, the counters are old), and a replay's
    Welcome hands out no group key, so its clients check none."""
    if not len(pdus.record):
        return chunk, pdus
    payload = chunk.payload
    last = np.r_[pdus.record[1:] != pdus.record[:-1], True]
    trailer = (last & (pdus.length == TRAILER_SIZE)
               & (pdus.types(payload) == AuthTrailerPdu.PDU_TYPE)
               & (pdus.families(payload) == EXTENSION_FAMILY))
    if not trailer.any():
        return chunk, pdus
    length = chunk.length.astype(np.int64)
    length[pdus.record[trailer]] -= TRAILER_SIZE
    cut = replace(chunk, length=length.astype(chunk.length.dtype),
                  payload=gather(payload, chunk.starts, length))
    if not length.all():
        cut = cut.take(length > 0)
    return cut, index_pdus(cut)

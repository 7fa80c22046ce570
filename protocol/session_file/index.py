"""Where the PDUs of a record chunk lie, from their DIS length fields, and which of them
are Entity States (any size: 144 bytes plus 16 per variable parameter record) or events.

One numpy pass per PDU position within a datagram, never a Python step per record.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from dve.protocol.batch import ESPDU_SIZE, VP_COUNT_OFFSET, entity_state_sizes
from dve.protocol.extension import EXTENSION_FAMILY, EventSequencePdu
from dve.protocol.header import PduType
from dve.protocol.session.keys import entity_keys
from dve.protocol.session_file.format import RecordChunk

_ESPDU = int(PduType.ENTITY_STATE)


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
        size = _length_field(payload, here)
        fits = (size >= 12) & (size <= room)
        valid[active[~fits]] = False
        active, here, size = active[fits], here[fits], size[fits]
        records.append(active)
        offsets.append(here)
        lengths.append(size)
        pos[active] = here + size
        active = active[pos[active] < ends[active]]
    valid[active] = False  # more parts than max_parts: not a bundle we trust
    return in_payload_order(records, offsets, lengths, valid)


def in_payload_order(records: list[np.ndarray], starts: list[np.ndarray],
                     lengths: list[np.ndarray], valid: np.ndarray) -> PduIndex:
    """The index of PDUs found in pieces (per position, or per leniently read datagram):
    those of valid records, sorted by offset (payload order is record order)."""
    if not records:
        empty = np.zeros(0, np.int64)
        return PduIndex(empty, empty, empty, valid)
    record = np.concatenate(records)
    keep = valid[record]
    start = np.concatenate(starts)[keep]
    order = np.argsort(start, kind="stable")
    return PduIndex(record[keep][order], start[order], np.concatenate(lengths)[keep][order],
                    valid)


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
    """The Entity State PDUs of a chunk, of any size (144 bytes and 16 per variable
    parameter record: a tracked avatar's carries its head): packed entity keys, their
    offsets in the payload and the record each came from, in receive order."""
    pdus = index_pdus(chunk) if pdus is None else pdus
    payload = chunk.payload
    pick = np.flatnonzero((pdus.types(payload) == _ESPDU) & (pdus.length >= ESPDU_SIZE))
    starts = pdus.start[pick]
    size = entity_state_sizes(payload, starts)
    # the records fill the PDU and its Length field says so: a lenient index (a capture's
    # PDU whose Length field its layout contradicts) never puts a row in a snapshot that
    # clients reject
    fits = (pdus.length[pick] == size) & (_length_field(payload, starts) == size)
    starts, pick = starts[fits], pick[fits]
    ids = espdu_rows(payload, starts, slice(12, 18))
    return packed_entity_keys(ids, 0), starts, pdus.record[pick]


def _length_field(payload: np.ndarray, starts: np.ndarray) -> np.ndarray:
    return payload[starts + 8].astype(np.int64) << 8 | payload[starts + 9]


def fixed_parts(rows: np.ndarray) -> np.ndarray:
    """The 144-byte PDUs of Entity State rows (m, >= 144): their variable parameter records
    cut off, Length and count set to match (a copy only when some row had records), so a
    batch decoder and a 144-byte late-join frame take them."""
    fixed = rows[:, :ESPDU_SIZE]
    if not fixed[:, VP_COUNT_OFFSET].any():
        return fixed
    fixed = fixed.copy()
    fixed[:, 8:10] = ESPDU_SIZE >> 8, ESPDU_SIZE & 0xFF
    fixed[:, VP_COUNT_OFFSET] = 0
    return fixed


def entity_state_rows(
    chunk: RecordChunk, pdus: PduIndex | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Like :func:`entity_state_starts` with each PDU's first 144 bytes instead of offsets
    (its :func:`fixed_parts`: what the batch decoder takes)."""
    keys, starts, records = entity_state_starts(chunk, pdus)
    return keys, fixed_parts(espdu_rows(chunk.payload, starts)), records


def latest_rows(
    payload: np.ndarray, keys: np.ndarray, starts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The last PDU of each key (sorted keys, (k, w) bytes): only those are gathered. Rows
    are whole PDUs, zero-padded to the longest (w is 144 unless one has records, such as a
    tracked avatar's head: what :meth:`.SessionState.add_states` takes)."""
    unique, first = np.unique(keys[::-1], return_index=True)
    picked = starts[len(keys) - 1 - first]
    size = entity_state_sizes(payload, picked)
    width = int(size.max(initial=ESPDU_SIZE))
    if width == ESPDU_SIZE:
        return unique, espdu_rows(payload, picked)
    # whole rows of a sliding window: one copy per row, not an index per byte
    padded = np.concatenate((payload, np.zeros(width, np.uint8)))
    rows = sliding_window_view(padded, width)[picked]
    for shorter in np.unique(size[size < width]).tolist():  # a few sizes, not rows
        rows[size == shorter, shorter:] = 0  # the next PDU's bytes are not its
    return unique, rows


def event_records(chunk: RecordChunk, pdus: PduIndex | None = None) -> np.ndarray:
    """Records holding an EventSequence (sequenced event datagrams, in either layout of
    :mod:`dve.protocol.event_datagram`), sorted, each once."""
    pdus = index_pdus(chunk) if pdus is None else pdus
    payload = chunk.payload
    tagged = (pdus.types(payload) == EventSequencePdu.PDU_TYPE) & (
        pdus.families(payload) == EXTENSION_FAMILY
    )
    return np.unique(pdus.record[tagged])


def packed_entity_keys(rows: np.ndarray, at: int = 12) -> np.ndarray:
    """Packed keys of the 6-byte entity ids at column ``at`` of byte rows."""
    return entity_keys(np.ascontiguousarray(rows[:, at : at + 6]).view(">u2"))

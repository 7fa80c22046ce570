"""The replayed world at some instant of a session: each entity's latest Entity State
(its head included), the last sequence per event channel and the owners. What a seek or a
late joiner of a replay starts from, and what a rotated recording's next part begins with.
"""

from __future__ import annotations

import numpy as np

from dve.protocol.batch import (
    ESPDU_SIZE,
    HEAD_PARAMETERS,
    HEAD_SIZE,
    VP_COUNT_OFFSET,
    EntityStateBatch,
    decode_entity_states,
    entity_state_block_offsets,
    entity_state_sizes,
    head_parameters,
    read_heads,
)
from dve.protocol.bundle import unbundle
from dve.protocol.codec import decode
from dve.protocol.errors import ProtocolError
from dve.protocol.event_datagram import tagged_events
from dve.protocol.extension import EventSequencePdu
from dve.protocol.pdus import RemoveEntityPdu
from dve.protocol.session.keys import entity_key, entity_keys, owner_rows
from dve.protocol.session.ownership import is_announce, released_to_server
from dve.protocol.session_file.format import RecordChunk, StartState
from dve.protocol.session_file.index import (
    PduIndex,
    entity_state_starts,
    espdu_rows,
    event_records,
    fixed_parts,
    index_pdus,
    latest_rows,
    packed_entity_keys,
)

#: Entity State rows a SessionState collects before it merges them into its table.
MERGE_ROWS = 65536
#: An entity's head, beside its 144 bytes: whether it has one, elevation and rotation, and
#: the change indicator its records carried.
HEAD_DTYPE = np.dtype([("on", "?"), ("value", "<f4", (2,)), ("change", "u1")])


class SessionState:
    """What a late joiner needs at some point of a session: each entity's latest Entity
    State PDU, the last sequence per event channel and the owners.

    Each entity is its PDU's first 144 bytes (Length and record count set to match) and its
    head (:data:`HEAD_DTYPE`): a tracked avatar's PDU is 176 bytes, so keeping the fixed part
    in one (k, 144) table and the head beside it keeps every column a plain array. Records
    that are not a head (another tool's turret) are not kept: dve shows heads only.

    Entity State rows are collected per chunk and merged lazily (one sort when someone asks),
    so following a session costs a gather per chunk, not a dictionary update per PDU.
    """

    def __init__(self, start: StartState | None = None) -> None:
        self.keys = np.zeros(0, np.int64)
        self.rows = np.zeros((0, ESPDU_SIZE), np.uint8)
        self.head = np.zeros(0, HEAD_DTYPE)
        self.channels: dict[int, int] = {}
        #: entity key -> (owner site, owner application)
        self.owners: dict[int, tuple[int, int]] = {}
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._pending_rows = 0
        if start is not None:
            data = np.frombuffer(start.states, np.uint8)
            starts = entity_state_block_offsets(start.states)[:-1]
            keys = packed_entity_keys(espdu_rows(data, starts, slice(12, 18)), 0)
            self.add_states(*latest_rows(data, keys, starts))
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
        """Entity State PDUs, later ones winning: packed keys and (m, w >= 144) bytes, each
        row a whole PDU, zero-padded (what :func:`.latest_rows` gives). A row whose records
        do not fit its w bytes keeps no head."""
        if len(keys):
            self._pending.append((keys, fixed_parts(rows), _heads_of(rows)))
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
            self.keys, self.rows, self.head = self.keys[keep], self.rows[keep], self.head[keep]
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
        keys = np.concatenate([self.keys, *(k for k, _, _ in self._pending)])
        rows = np.concatenate([self.rows, *(r for _, r, _ in self._pending)])
        head = np.concatenate([self.head, *(h for _, _, h in self._pending)])
        self._pending = []
        self._pending_rows = 0
        # the last occurrence of each key wins: unique on the reversed arrays
        unique, first = np.unique(keys[::-1], return_index=True)
        self.keys = unique
        self.rows = rows[::-1][first]
        self.head = head[::-1][first]

    def entity_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """(keys, (k, 144) Entity State bytes) of every entity, sorted by key: the PDUs
        without their heads (:meth:`heads` has those, :meth:`entity_pdus` puts them back)."""
        self._merge()
        return self.keys, self.rows

    def heads(self) -> np.ndarray:
        """Each entity's head (:data:`HEAD_DTYPE`), in :meth:`entity_rows` order."""
        self._merge()
        return self.head

    def entity_states(self) -> EntityStateBatch:
        """Every entity's Entity State as a batch, heads included (what a seek shows)."""
        _, rows = self.entity_rows()
        batch = decode_entity_states(rows.tobytes())
        batch.has_head, batch.head, batch.head_change = (
            self.head["on"].copy(), self.head["value"].copy(), self.head["change"].copy())
        return batch

    def entity_pdus(self) -> tuple[bytes, np.ndarray]:
        """Every entity's whole PDU, back to back, a tracked avatar's with its two head
        records (176 bytes), and where each starts (``k + 1`` offsets, the last the end):
        a late-join answer's states, with its 144-byte fields as recorded."""
        _, rows = self.entity_rows()
        on = self.head["on"]
        sizes = np.where(on, ESPDU_SIZE + HEAD_SIZE, ESPDU_SIZE)
        offsets = np.concatenate(([0], np.cumsum(sizes)))
        out = np.empty(int(offsets[-1]), np.uint8)
        fixed = rows.copy()
        fixed[on, 8:10] = (ESPDU_SIZE + HEAD_SIZE) >> 8, (ESPDU_SIZE + HEAD_SIZE) & 0xFF
        fixed[on, VP_COUNT_OFFSET] = len(HEAD_PARAMETERS)
        out[offsets[:-1, None] + np.arange(ESPDU_SIZE)] = fixed
        tails = head_parameters(self.head["value"][on], self.head["change"][on])
        out[offsets[:-1][on, None] + ESPDU_SIZE + np.arange(HEAD_SIZE)] = tails
        return out.tobytes(), offsets

    def start_state(self, simulation_time: float) -> StartState:
        return StartState(
            simulation_time,
            dict(self.channels),
            owner_rows(self.owners),
            self.entity_pdus()[0],
        )


def _heads_of(rows: np.ndarray) -> np.ndarray:
    """The heads of whole-PDU rows (m, w), :data:`HEAD_DTYPE`; none where the records do not
    fit the row."""
    head = np.zeros(len(rows), HEAD_DTYPE)
    width = rows.shape[1]
    if width == ESPDU_SIZE or not rows[:, VP_COUNT_OFFSET].any():
        return head
    flat = np.ascontiguousarray(rows).reshape(-1)
    starts = np.arange(len(rows)) * width
    whole = np.flatnonzero(entity_state_sizes(flat, starts) <= width)
    head["on"][whole], head["value"][whole], head["change"][whole] = read_heads(
        flat, starts[whole])
    return head

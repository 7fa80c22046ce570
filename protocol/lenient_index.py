"""The PDU index of a record chunk, read leniently (:mod:`.lenient`): for the capture tools.

:func:`~.session_file.index.index_pdus` walks every datagram's length fields at once and leaves
out a datagram whose lengths do not add up. ``dve inspect``, ``dve export`` and
``dve replay`` read other software's captures, so they take this index instead: the
datagrams the strict walk could not frame, and those holding a PDU whose Length field its
layout may contradict (a fixed-size type of another length, an Entity State whose size is
not its variable parameters', or a type with variable parts, which only decoding checks),
are read one by one with :func:`~.lenient.read_dis`, and what was forgiven is counted.
Everything else keeps the one numpy pass.
"""

from __future__ import annotations

import numpy as np

from dve.protocol.batch import entity_state_sizes
from dve.protocol.errors import ProtocolError
from dve.protocol.header import PduType
from dve.protocol.lenient import Leniency, read_dis
from dve.protocol.pdus import STANDARD_PDUS
from dve.protocol.session_file.format import RecordChunk
from dve.protocol.session_file.index import PduIndex, in_payload_order, index_pdus


def _layout_sizes() -> np.ndarray:
    """Per PDU type: the size of its PDUs (0: a type with variable parts, decoded to check;
    -1: a type the codec does not implement, or dve's own, not checked)."""
    sizes = np.full(256, -1, np.int64)
    for pdu_type, cls in STANDARD_PDUS.items():
        sizes[pdu_type] = 0 if cls.TAILS else cls.fixed_struct.size
    return sizes


_SIZES = _layout_sizes()


def lenient_index(chunk: RecordChunk, leniency: Leniency,
                  pdus: PduIndex | None = None) -> PduIndex:
    """``pdus`` (the strict index, made here when None) with the datagrams it could not
    frame read leniently: a datagram with at least one readable PDU becomes valid, its
    parts indexed where they lie. One that has none stays invalid and counts nothing."""
    pdus = index_pdus(chunk) if pdus is None else pdus
    payload = chunk.payload
    suspect = ~pdus.valid
    types = pdus.types(payload)
    size = _SIZES[types]
    state = types == PduType.ENTITY_STATE
    size[state] = entity_state_sizes(payload, pdus.start[state])
    suspect[pdus.record[(size == 0) | ((size > 0) & (size != pdus.length))]] = True
    redo = np.flatnonzero(suspect)
    if not len(redo):
        return pdus
    keep = ~suspect[pdus.record]
    records, starts, lengths = [pdus.record[keep]], [pdus.start[keep]], [pdus.length[keep]]
    valid = pdus.valid.copy()
    begins = chunk.starts
    for record in redo.tolist():
        read = read_dis(chunk.datagram(record), leniency)
        valid[record] = read is not None
        if read is not None:
            good = [part for part in read.parts if not isinstance(part.item, ProtocolError)]
            records.append(np.full(len(good), record, np.int64))
            starts.append(int(begins[record]) + np.array([p.offset for p in good], np.int64))
            lengths.append(np.array([p.size for p in good], np.int64))
    return in_payload_order(records, starts, lengths, valid)

"""The one home of packed entity keys, vectorised DIS timestamps and the release rule
(protocol/session/, protocol/header.py): vector and scalar forms agree."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from dve.protocol.enums import TransferRole
from dve.protocol.header import dis_timestamp, dis_timestamps
from dve.protocol.pdus import TransferOwnershipPdu
from dve.protocol.records import EntityId
from dve.protocol.session.keys import (
    entity_key,
    entity_keys,
    key_to_id,
    keys_to_ids,
    owner_rows,
)
from dve.protocol.session.ownership import released_to_server
from dve.protocol.session_file import packed_entity_keys

u16 = st.integers(0, 0xFFFF)
ids = st.lists(st.tuples(u16, u16, u16), min_size=1, max_size=20)


@given(ids)
def test_vector_and_scalar_keys_agree(rows: list[tuple[int, int, int]]) -> None:
    keys = entity_keys(np.array(rows))
    assert keys.tolist() == [entity_key(r) for r in rows]
    assert [tuple(key_to_id(k)) for k in keys.tolist()] == rows
    assert keys_to_ids(keys).tolist() == [list(r) for r in rows]
    wire = np.array(rows, ">u2").view(np.uint8).reshape(len(rows), 6)
    assert packed_entity_keys(np.pad(wire, ((0, 0), (12, 0)))).tolist() == keys.tolist()


def test_owner_rows_sorted_by_key() -> None:
    owners = {entity_key((1, 1, 9)): (2, 3), entity_key((1, 1, 2)): (4, 5)}
    assert owner_rows(owners).tolist() == [[1, 1, 2, 4, 5], [1, 1, 9, 2, 3]]
    assert owner_rows({}).shape == (0, 5)


@given(st.lists(st.floats(-1e7, 1e7), min_size=1, max_size=20), st.booleans())
def test_vector_and_scalar_timestamps_agree(times: list[float], absolute: bool) -> None:
    stamps = dis_timestamps(np.array(times), absolute)
    assert stamps.dtype == np.uint32
    assert stamps.tolist() == [dis_timestamp(t, absolute) for t in times]


def test_timestamps_broadcast_one_time_over_per_pdu_flags() -> None:
    flags = np.array([0, 1, 1, 0], np.uint8)
    assert dis_timestamps(1234.5, flags).tolist() == [
        dis_timestamp(1234.5, bool(f)) for f in flags]


SERVER = EntityId(1, 1, 0)


def announce(receiving: EntityId, sender: EntityId = SERVER) -> TransferOwnershipPdu:
    return TransferOwnershipPdu(originating_id=sender, receiving_id=receiving,
                                transfer_type=TransferRole.ANNOUNCE,
                                transfer_entity_id=EntityId(1, 1, 7))


def test_a_grant_back_to_the_server_is_a_release() -> None:
    assert released_to_server(announce(EntityId(1, 1, 0)))
    assert released_to_server(announce(EntityId(1, 1, 0), sender=EntityId(0, 0, 0)))
    assert not released_to_server(announce(EntityId(1, 2, 0)))

"""Tracked heads beyond the live stream: Entity State blocks of any size (144 bytes, a
tracked avatar's 176) decode at once with their heads, and a late joiner of a live server
gets the avatar with its head in the snapshot, not level until the avatar's next update."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.client.late_join import SnapshotAssembler
from dve.protocol.batch import (
    EntityStateBatch,
    decode_entity_state_block,
    encode_entity_states,
    entity_state_block_offsets,
    entity_state_offsets,
)
from dve.protocol.errors import LengthMismatch
from dve.protocol.extension import TrackerSensor, TrackerStatePdu
from dve.protocol.frames import FRAME_LENGTH
from dve.protocol.session import late_join
from dve.protocol.session.late_join import FRAME_ENTITIES, LateJoinAssembler
from dve.server.app import Server, load_server_world
from dve.server.config import ServerSettings
from dve.server.late_join import late_join_frames
from dve.server.pipeline import run_tick
from dve.sim.orientation import euler_to_quat


def _batch(heads: list[bool]) -> EntityStateBatch:
    n = len(heads)
    batch = EntityStateBatch.zeros(n)
    batch.entity_id[:] = np.column_stack([np.ones(n), np.ones(n), np.arange(1, n + 1)])
    batch.location[:, 0] = np.arange(n)
    batch.has_head[:] = heads
    batch.head[:] = np.column_stack([np.arange(n) * 0.01, -np.arange(n) * 0.02])
    batch.head_change[:] = np.arange(n) % 256
    batch.head[~batch.has_head] = 0.0
    batch.head_change[~batch.has_head] = 0
    return batch


@settings(max_examples=40, deadline=None)
@given(st.lists(st.booleans(), max_size=1200))
def test_blocks_of_any_size_decode_with_their_heads(heads: list[bool]) -> None:
    batch = _batch(heads)
    block = encode_entity_states(batch)
    np.testing.assert_array_equal(entity_state_block_offsets(block), entity_state_offsets(batch))
    got = decode_entity_state_block(block)
    assert got.entity_id.tolist() == batch.entity_id.tolist()
    assert got.has_head.tolist() == heads
    np.testing.assert_array_equal(got.head, batch.head)
    np.testing.assert_array_equal(got.head_change, batch.head_change)
    np.testing.assert_array_equal(got.location, batch.location)


@pytest.mark.parametrize("cut", [1, 16, 32, 64])
def test_a_block_that_is_not_whole_pdus_is_refused(cut: int) -> None:
    block = bytes(encode_entity_states(_batch([False, True, True, False])))
    with pytest.raises(LengthMismatch):
        decode_entity_state_block(block[:-cut])


def test_late_join_frames_carry_headed_pdus_whole() -> None:
    """Frames hold FRAME_ENTITIES PDUs each whatever their sizes; the count holds."""
    heads = [i % 3 == 0 for i in range(2 * FRAME_ENTITIES + 5)]
    block = bytes(encode_entity_states(_batch(heads)))
    framed = late_join.late_join_frames(late_join.LateJoinHeader(0.0, "", {}, len(heads)), block)
    assert len(framed) == 2 + 3
    assembler = LateJoinAssembler()
    for piece in framed:
        assembler.add(piece[FRAME_LENGTH.size:])
    _, states = assembler.result()
    assert states == block


def test_a_late_joiner_gets_the_tracked_head() -> None:
    loaded, world_hash = load_server_world(None)
    server = Server(ServerSettings(), loaded, world_hash)
    welcome = server.clients.join(1, "nodder", ("127.0.0.1", 4000), True, True, 0.0)
    session = server.sessions.get(welcome.session_token)
    pose = tuple(euler_to_quat(np.array([0.7, 0.4, -0.15])))
    sensor = TrackerSensor(sensor=0, position=(2.0, -6.0, 1.7), orientation=pose, timestamp=0.0)
    for _ in range(5):
        assert server.tracker_state(session, TrackerStatePdu(entity_id=welcome.avatar,
                                                             sensors=(sensor,)))
        run_tick(server)
    assembler = SnapshotAssembler()
    for piece in late_join_frames(server.table, world_hash, {0: 0}):
        assembler.add(piece[FRAME_LENGTH.size:])
    states = assembler.result().states
    (row,) = np.flatnonzero(states.entity_id[:, 2] == welcome.avatar.entity)
    assert states.has_head.sum() == 1 and states.has_head[row]
    np.testing.assert_allclose(states.head[row], (0.4, -0.15), atol=1e-5)

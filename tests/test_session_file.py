"""The .dvr codec: round trips, a file cut anywhere, a flipped bit losing only its chunk,
repair, the vectorised PDU walk and the late-join state it feeds."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.protocol.batch import EntityStateBatch, encode_entity_states
from dve.protocol.bundle import bundle
from dve.protocol.extension import EventSequencePdu, GroupPlan
from dve.protocol.header import PduHeader
from dve.protocol.pdus import RemoveEntityPdu
from dve.protocol.records import EntityId
from dve.protocol.session_file import (
    CHUNK_HEAD_SIZE,
    FLAG_UNICAST,
    DamagedChunk,
    DamagedHeader,
    NotASessionFile,
    RecordError,
    SessionEncoder,
    SessionHeader,
    SessionState,
    StartState,
    UnsupportedVersion,
    decode_header,
    encode_header,
    event_records,
    index_pdus,
    load_records,
    repaired,
    scan,
)

PLAN = GroupPlan(25.0, "239.255.1.0/24", 256, 3000)

datagrams = st.lists(
    st.tuples(st.integers(0, 10**12), st.integers(0, 2**32 - 1), st.integers(0, 65535),
              st.integers(0, 2**32 - 1), st.integers(0, 65535), st.binary(min_size=1, max_size=300),
              st.sampled_from([0, FLAG_UNICAST])),
    max_size=40)


def _states(n: int, x: float = 0.0) -> bytes:
    batch = EntityStateBatch.zeros(n)
    batch.entity_id[:] = np.column_stack([np.ones(n), np.ones(n), np.arange(1, n + 1)])
    batch.location[:, 0] = x + np.arange(n)
    return encode_entity_states(batch)


def _header(**kw) -> SessionHeader:
    start = StartState(12.5, {0: 3}, np.array([[1, 1, 2, 2, 1]]), _states(4))
    return SessionHeader(exercise=3, group_plan=PLAN, world_hash="ab" * 32,
                         start_time_ns=1_700_000_000_000_000_000, start_state=start, **kw)


def _file(chunks: list[list[tuple]], close: bool = True) -> bytes:
    encoder = SessionEncoder()
    out = bytearray(encoder.start(_header()))
    for records in chunks:
        for t, src, sport, dst, dport, payload, flags in records:
            encoder.add(t, src, sport, dst, dport, payload, flags)
        out += encoder.flush()
    if close:
        out += encoder.close()
    return bytes(out)


def _records(data: bytes) -> list[tuple]:
    found = scan(data)
    out = []
    for offset in found.chunks["offset"].tolist():
        chunk = load_records(data, offset)
        for i in range(len(chunk)):
            out.append((int(chunk.time_ns[i]), int(chunk.src_addr[i]), int(chunk.src_port[i]),
                        int(chunk.dst_addr[i]), int(chunk.dst_port[i]), chunk.datagram(i),
                        int(chunk.flags[i])))
    return out


@settings(max_examples=60, deadline=None)
@given(st.lists(datagrams, max_size=5), st.booleans())
def test_records_round_trip_closed_and_unclosed(chunks, close) -> None:
    data = _file(chunks, close)
    found = scan(data)
    assert found.closed is close and not found.damage
    # the writer keeps each chunk in time order (a stable sort of what it was given)
    assert _records(data) == [r for chunk in chunks for r in sorted(chunk, key=lambda r: r[0])]


def test_header_round_trip_keeps_plan_snapshot_and_times() -> None:
    header, end = decode_header(encode_header(_header(part=2, source="10.0.0.1:3001")))
    assert header.group_plan == PLAN and header.exercise == 3 and header.part == 2
    assert header.start_time == pytest.approx(1.7e9) and header.source == "10.0.0.1:3001"
    state = header.start_state
    assert state.simulation_time == 12.5 and state.channels == {0: 3}
    assert state.owners.tolist() == [[1, 1, 2, 2, 1]] and state.entities == 4
    assert end == len(encode_header(_header(part=2, source="10.0.0.1:3001")))


def test_bad_headers_raise_specific_errors() -> None:
    good = encode_header(_header())
    with pytest.raises(NotASessionFile):
        decode_header(b"PK\x03\x04 not a session")
    with pytest.raises(DamagedHeader, match=r"truncated|runs past"):
        decode_header(good[: len(good) // 2])
    flipped = bytearray(good)
    flipped[-5] ^= 0x10
    with pytest.raises(DamagedHeader, match="CRC"):
        decode_header(bytes(flipped))
    newer = bytearray(good)
    newer[8] = 99
    with pytest.raises(UnsupportedVersion):
        decode_header(bytes(newer))


def _three_chunks() -> tuple[bytes, list[list[tuple]]]:
    chunks = [[(i * 1000 + j, 1, 2, 3, 4, bytes([i, j]) * 20, 0) for j in range(10)]
              for i in range(3)]
    return _file(chunks, close=False), chunks


@pytest.mark.parametrize("cut", [1, 7, 15, 40, 100])
def test_truncated_file_reads_up_to_its_last_whole_chunk(cut: int) -> None:
    data, chunks = _three_chunks()
    found = scan(data[:-cut])
    assert [r for c in chunks[:2] for r in c] == _records(data[:-cut])
    assert len(found.damage) == 1 and "tail" in found.damage[0].reason
    assert any("not closed" in w for w in found.warnings())


def test_bit_flip_loses_only_the_damaged_chunk_and_says_where() -> None:
    data, chunks = _three_chunks()
    second = int(scan(data).chunks["offset"][1])
    # body, padding, length, magic
    for where in (second + CHUNK_HEAD_SIZE + 30, second + 5, second + 9, second):
        flipped = bytearray(data)
        flipped[where] ^= 0x04
        found = scan(bytes(flipped))
        assert _records(bytes(flipped)) == chunks[0] + chunks[2], where
        assert len(found.damage) == 1 and found.damage[0].offset == second
        with pytest.raises(DamagedChunk, match=f"offset {second}"):
            load_records(bytes(flipped), second)


def test_a_closed_file_with_a_flipped_bit_reports_it_on_load() -> None:
    data = _file([[(1, 1, 2, 3, 4, b"abc" * 30, 0)], [(5, 1, 2, 3, 4, b"xyz" * 30, 0)]])
    found = scan(data)
    assert found.closed
    flipped = bytearray(data)
    flipped[int(found.chunks["offset"][1]) + CHUNK_HEAD_SIZE + 10] ^= 1
    with pytest.raises(DamagedChunk):
        load_records(bytes(flipped), int(found.chunks["offset"][1]))
    assert load_records(bytes(flipped), int(found.chunks["offset"][0])).datagram(0) == b"abc" * 30


def test_repair_rebuilds_the_index_of_a_killed_or_damaged_file() -> None:
    data, chunks = _three_chunks()
    damaged = bytearray(data[:-3])
    second = int(scan(data).chunks["offset"][1])
    damaged[second + CHUNK_HEAD_SIZE + 3] ^= 0xFF
    fixed, found = repaired(bytes(damaged))
    # the flipped chunk and the cut one after it: no whole chunk to resume at
    assert [(d.offset, d.offset + d.length) for d in found.damage] == [(second, len(damaged))]
    again = scan(fixed)
    assert again.closed and not again.damage
    assert _records(fixed) == chunks[0]


def test_repair_drops_a_damaged_chunk_that_a_closed_file_still_indexes() -> None:
    data = _file([[(1, 1, 2, 3, 4, b"abc" * 30, 0)], [(5, 1, 2, 3, 4, b"xyz" * 30, 0)]])
    flipped = bytearray(data)
    flipped[int(scan(data).chunks["offset"][0]) + CHUNK_HEAD_SIZE + 10] ^= 1
    fixed, found = repaired(bytes(flipped))
    assert len(found.damage) == 1 and scan(fixed).closed
    assert [r[5] for r in _records(fixed)] == [b"xyz" * 30]


def test_periodic_index_chunks_are_walked_over() -> None:
    encoder = SessionEncoder()
    out = bytearray(encoder.start(_header()))
    for i in range(4):
        encoder.add(i, 1, 1, 1, 1, b"p%d" % i)
        out += encoder.flush() + encoder.index()
    found = scan(bytes(out))
    assert not found.closed and not found.damage and found.records == 4


def test_records_that_cannot_be_stored_are_refused() -> None:
    encoder = SessionEncoder()
    with pytest.raises(RecordError):
        encoder.add(0, 1, 1, 1, 1, b"")
    with pytest.raises(RecordError):
        encoder.add(0, 1, 1, 1, 1, b"x" * 70000)


def test_pdu_walk_finds_bundled_pdus_and_leaves_foreign_datagrams_alone() -> None:
    states = _states(3)
    bundled = bundle([states[:144], states[144:288], states[288:]])[0]
    encoder = SessionEncoder()
    encoder.start(_header())
    for payload in (bundled, b"\x07not dis at all, just bytes", states[:144]):
        encoder.add(0, 1, 1, 1, 1, payload)
    chunk = load_records(encoder.flush(), 0)
    pdus = index_pdus(chunk)
    assert pdus.valid.tolist() == [True, False, True]
    assert pdus.record.tolist() == [0, 0, 0, 2]
    assert pdus.start.tolist() == [0, 144, 288, len(bundled) + 27]


@pytest.mark.parametrize("old_layout", [False, True])
def test_state_follows_states_events_and_removals(old_layout: bool) -> None:
    """Events in the server's layout (standard PDU first) and in the one recordings made
    before it hold (EventSequence first) are followed alike."""
    state = SessionState(_header().start_state)
    encoder = SessionEncoder()
    encoder.start(_header())
    encoder.add(1, 1, 1, 1, 1, _states(2, x=100.0))  # entities 1 and 2 move
    remove = RemoveEntityPdu(header=PduHeader(), originating_id=EntityId(1, 1, 0),
                             receiving_id=EntityId(1, 1, 3), request_id=1).encode()
    tag = EventSequencePdu(channel=0, sequence=4).encode()
    encoder.add(2, 1, 1, 1, 1, tag + remove if old_layout else remove + tag)
    chunk = load_records(encoder.flush(), 0)
    assert event_records(chunk).tolist() == [1]
    state.update(chunk)
    keys, rows = state.entity_rows()
    assert (keys & 0xFFFF).tolist() == [1, 2, 4]
    locations = rows[:, 48:56].copy().view(">f8").ravel()
    assert locations.tolist() == [100.0, 101.0, 3.0]
    assert state.channels == {0: 4}
    assert state.start_state(20.0).entities == 3


def test_state_merges_as_it_goes_so_a_long_session_stays_small() -> None:
    from dve.protocol.session_file import MERGE_ROWS

    state = SessionState()
    rows = np.frombuffer(_states(4), np.uint8).reshape(-1, 144)
    keys = np.arange(4, dtype=np.int64)
    for _ in range(MERGE_ROWS // 4 + 10):
        state.add_states(keys, rows)
    assert len(state._pending) < 20 and len(state.keys) == 4


# --------------------------------------------------------------------------- tracked heads


def _avatar(x: float, pitch: float, change: int) -> EntityStateBatch:
    """Entity 1:1:9, a tracked avatar: its PDU is 176 bytes, the head behind its 144."""
    batch = EntityStateBatch.zeros(1)
    batch.entity_id[:] = (1, 1, 9)
    batch.location[:, 0] = x
    batch.has_head[:] = True
    batch.head[:] = (pitch, -0.25)
    batch.head_change[:] = change
    return batch


def _tracked_file() -> bytes:
    """A session whose bundles mix the start state's 144-byte PDUs with a headed one."""
    encoder = SessionEncoder()
    out = bytearray(encoder.start(_header()))
    for tick in range(6):
        others = np.frombuffer(_states(4, x=float(tick)), np.uint8)
        datagram = others.tobytes() + bytes(encode_entity_states(_avatar(tick, 0.1 * tick, tick)))
        encoder.add(tick * 10**8, 1, 3000, 2, 3000, datagram)
        if tick % 2:
            out += encoder.flush()
    return bytes(out + encoder.close())


def _state_at(data: bytes, time_ns: int) -> SessionState:
    found = scan(data)
    state = SessionState(found.header.start_state)
    for offset in found.chunks["offset"].tolist():
        chunk = load_records(data, offset)
        state.update(chunk.take(chunk.time_ns.astype(np.int64) <= time_ns))
    return state


def test_a_tracked_avatar_and_its_head_are_in_the_state_at_any_time() -> None:
    """176-byte Entity States (a tracked head) are indexed like 144-byte ones: the avatar
    is in the seek state with the head of its last PDU, not missing until the next one."""
    state = _state_at(_tracked_file(), 3 * 10**8)
    batch = state.entity_states()
    assert batch.entity_id[:, 2].tolist() == [1, 2, 3, 4, 9]
    assert batch.has_head.tolist() == [False] * 4 + [True]
    np.testing.assert_allclose(batch.head[4], (0.3, -0.25), atol=1e-6)
    assert batch.head_change[4] == 3 and batch.location[4, 0] == 3.0
    _, rows = state.entity_rows()  # the 144-byte parts, what a batch decoder takes
    assert rows.shape == (5, 144) and not rows[:, 19].any() and (rows[:, 9] == 144).all()


def test_a_start_state_with_a_head_round_trips_through_the_header() -> None:
    """A rotated recording's next part starts from the state, head included."""
    start = _state_at(_tracked_file(), 10**9).start_state(20.0)
    assert start.entities == 5 and len(start.states) == 4 * 144 + 176
    header, _ = decode_header(encode_header(SessionHeader(
        exercise=3, group_plan=PLAN, world_hash="", start_time_ns=0, start_state=start)))
    batch = SessionState(header.start_state).entity_states()
    assert batch.has_head.tolist() == [False] * 4 + [True]
    np.testing.assert_allclose(batch.head[4], (0.5, -0.25), atol=1e-6)


def test_a_start_state_that_is_not_whole_pdus_is_a_damaged_header() -> None:
    start = StartState(0.0, {}, np.zeros((0, 5), np.int64), _states(2)[:-16])
    with pytest.raises(DamagedHeader):
        decode_header(encode_header(SessionHeader(exercise=1, group_plan=PLAN, world_hash="",
                                                  start_time_ns=0, start_state=start)))

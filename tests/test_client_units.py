"""Sans-I/O parts of the client: recovery, datagram sorting, remote table, snapshot frames,
session trailer, membership hysteresis, rates, chat."""

from __future__ import annotations

import random

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.client.chat import ChatLog, chat_pdu, chat_text
from dve.client.errors import GroupPlanError, SnapshotError
from dve.client.late_join import SnapshotAssembler, parse_world_url
from dve.client.membership import CellMembership, pool_of
from dve.client.receiver import DatagramReader, parse_datagram
from dve.client.remote import SERVER_OWNED, RemoteEntities, entity_key
from dve.client.session import Session
from dve.client.stats import RateMeter, extrapolation_error
from dve.protocol.auth import compute_mac
from dve.protocol.batch import EntityStateBatch, encode_entity_states
from dve.protocol.codec import decode_datagram
from dve.protocol.enums import TransferRole
from dve.protocol.extension import (
    AuthTrailerPdu,
    EventSequencePdu,
    GroupPlan,
    HeartbeatPdu,
    WelcomePdu,
)
from dve.protocol.pdus import (
    CreateEntityPdu,
    EntityStatePdu,
    RemoveEntityPdu,
    TransferOwnershipPdu,
)
from dve.protocol.records import EntityId, VariableParameter, Vector3Double
from dve.protocol.session.recovery import EventRecovery

PLAN = GroupPlan(cell_size=25.0, group_base="239.255.1.0/24", group_count=256, port=3000)


def states(n: int, x0: float = 0.0) -> EntityStateBatch:
    batch = EntityStateBatch.zeros(n)
    batch.entity_id[:] = [(1, 1, i + 1) for i in range(n)]
    batch.location[:, 0] = x0 + np.arange(n)
    batch.linear_velocity[:, 0] = 1.0
    batch.marking[:] = [f"e{i}".encode() for i in range(n)]
    return batch


# ---------------------------------------------------------------- recovery
@settings(max_examples=60, deadline=None)
@given(st.permutations(list(range(1, 21))), st.lists(st.integers(1, 20), max_size=10),
       st.integers(0, 20))
def test_every_event_released_once_in_order(order, repeats, snapshot_at) -> None:
    recovery = EventRecovery(random.Random(0))
    out: list[int] = []
    half = len(order) // 2
    for seq in order[:half]:  # before the snapshot: buffered
        out += recovery.receive(0, seq, seq, 0.0)
    assert out == []
    out += [e for _, e in recovery.start({0: snapshot_at})]
    for seq in order[half:] + repeats:
        out += recovery.receive(0, seq, seq, 0.0)
    assert out == list(range(snapshot_at + 1, 21))


def test_gap_nacked_after_backoff_with_doubling_then_resync() -> None:
    recovery = EventRecovery(random.Random(1), backoff=0.05, retries=5)
    recovery.start({0: 0})
    assert recovery.receive(0, 1, "a", 0.0) == ["a"]
    assert recovery.receive(0, 4, "d", 0.0) == []
    assert recovery.poll(0.0) == [] or recovery.channels[0].nack_at == 0.0
    times = []
    now = 0.0
    while not recovery.resync_needed and now < 10.0:
        for nack in recovery.poll(now):
            assert nack.channel == 0 and nack.ranges == ((2, 3),)
            times.append(now)
        now += 0.001
    assert len(times) == 5 and recovery.resync_needed
    gaps = np.diff(times)
    assert np.allclose(gaps, [0.1, 0.2, 0.4, 0.8], atol=0.002)


def test_filled_gap_stops_nacks_and_gone_needs_resync() -> None:
    recovery = EventRecovery(random.Random(2))
    recovery.start({0: 10})
    recovery.receive(0, 12, "b", 0.0)
    assert recovery.receive(0, 11, "a", 0.01) == ["a", "b"]
    assert recovery.poll(1.0) == [] and recovery.held() == 0
    recovery.receive(0, 14, "d", 1.0)
    recovery.gone(0, first_available=20)
    assert recovery.resync_needed


# ---------------------------------------------------------------- datagrams
@pytest.mark.parametrize("old_layout", [False, True])
def test_datagram_sorts_states_events_and_others(old_layout: bool) -> None:
    """The event PDU and its tag in either order: the server's (event first) or the one
    replays of older recordings carry (tag first, and then first in the datagram)."""
    block = encode_entity_states(states(3))
    variable = EntityStatePdu(entity_id=EntityId(1, 1, 9), location=Vector3Double(5, 6, 7),
                              variable_parameters=(VariableParameter(1, bytes(15)),))
    tag = EventSequencePdu(channel=0, sequence=7).encode()
    remove = RemoveEntityPdu(receiving_id=EntityId(1, 1, 2)).encode()
    hb = HeartbeatPdu(session_token=b"t" * 16, sequence=1, sent_time=0.5).encode()
    states_part = block + variable.encode()
    datagram = (tag + remove + states_part + hb if old_layout
                else states_part + remove + tag + hb)
    parsed = parse_datagram(datagram)
    assert parsed.states is not None and len(parsed.states) == 4
    assert parsed.states.entity_id[:, 2].tolist() == [1, 2, 3, 9]
    assert parsed.states.location[3].tolist() == [5, 6, 7]
    assert [(e.channel, e.sequence, type(e.pdu)) for e in parsed.events] == [
        (0, 7, RemoveEntityPdu)]
    assert [type(p) for p in parsed.others] == [HeartbeatPdu]
    assert parsed.pdus == 7


@pytest.mark.parametrize("bad", [
    b"\x07\x01\x01\x01" + bytes(8),  # length field 0
    encode_entity_states(states(1))[:-4],  # truncated
    EventSequencePdu(channel=0, sequence=1).encode(),  # tag with no event
    RemoveEntityPdu().encode() + EventSequencePdu(channel=0, sequence=1).encode() * 2,
    EventSequencePdu(channel=0, sequence=1).encode() * 2 + RemoveEntityPdu().encode(),
    b"",
])
def test_malformed_datagrams_are_counted_not_raised(bad: bytes) -> None:
    reader = DatagramReader()
    assert reader.read(bad) is None
    assert reader.dropped == 1


# ---------------------------------------------------------------- remote entities
def test_remote_table_events_owners_and_timeout() -> None:
    remote = RemoteEntities(timeout=1.0)
    remote.apply_states(0.0, states(3))
    frame = remote.frame(0.5)
    assert len(frame) == 3
    row = frame.find(entity_key((1, 1, 2)))
    assert frame.marking[row] == b"e1"
    assert np.allclose(frame.position[row], [1.5, 0, 0])  # x0 + v * 0.5
    remote.apply_event(RemoveEntityPdu(receiving_id=EntityId(1, 1, 2)))
    assert remote.frame(0.5).find(entity_key((1, 1, 2))) == -1
    remote.apply_event(TransferOwnershipPdu(receiving_id=EntityId(1, 5, 0),
                                            transfer_type=TransferRole.ANNOUNCE,
                                            transfer_entity_id=EntityId(1, 1, 3)))
    frame = remote.frame(0.5)
    assert frame.owner[frame.find(entity_key((1, 1, 3)))] == entity_key((1, 5, 0))
    assert frame.owner[frame.find(entity_key((1, 1, 1)))] == SERVER_OWNED
    remote.apply_event(TransferOwnershipPdu(receiving_id=EntityId(1, 1, 0),
                                            transfer_type=TransferRole.ANNOUNCE,
                                            transfer_entity_id=EntityId(1, 1, 3)))
    frame = remote.frame(0.5)
    assert frame.owner[frame.find(entity_key((1, 1, 3)))] == SERVER_OWNED  # back to the server
    remote.apply_event(CreateEntityPdu(receiving_id=EntityId(1, 1, 50)))
    assert len(remote.facts) == 3 and len(remote) == 2
    later = states(1)
    remote.apply_states(1.2, later)  # entity 1 refreshed; entity 3 silent since 0.0
    assert remote.expire(1.5).tolist() == [entity_key((1, 1, 3))]
    assert len(remote) == 1 and remote.expired == 1


def test_snapshot_owners_and_extrapolation_error() -> None:
    remote = RemoteEntities()
    remote.apply_states(0.0, states(2))
    remote.set_owners(np.array([[1, 1, 2, 4, 1]]))
    frame = remote.frame(0.0)
    assert frame.owner[frame.find(entity_key((1, 1, 2)))] == entity_key((4, 1, 0))
    err = extrapolation_error(frame.position, frame.position + np.array([[0, 0.3, 0], [0, 0.4, 0]]))
    assert err["error_max"] == pytest.approx(0.4) and err["error_mean"] == pytest.approx(0.35)


# ---------------------------------------------------------------- snapshot frames
def snapshot_frames(n: int, announced: int | None = None) -> list[bytes]:
    head = {"v": 1, "simulation_time": 3.5, "world_hash": "ab", "channels": {0: 42},
            "entities": n if announced is None else announced, "owners": [[1, 1, 1, 2, 1]]}
    return [msgpack.packb(head), encode_entity_states(states(n)), b""]


def test_snapshot_assembler() -> None:
    assembler = SnapshotAssembler()
    for payload in snapshot_frames(4):
        assembler.add(payload)
    snap = assembler.result()
    assert snap.channels == {0: 42} and snap.entities == 4 and snap.owners.shape == (1, 5)
    assert snap.simulation_time == 3.5


@pytest.mark.parametrize("frames", [
    snapshot_frames(2, announced=3),
    [b"\xc1"],
    [msgpack.packb({"v": 2})],
    [msgpack.packb({"v": 1, "simulation_time": 0, "world_hash": "", "channels": {0: 1},
                    "entities": 0}), b"\x00" * 100, b""],
])
def test_snapshot_assembler_refuses_malformed(frames: list[bytes]) -> None:
    assembler = SnapshotAssembler()
    with pytest.raises(SnapshotError):
        for payload in frames:
            assembler.add(payload)
        assembler.result()


def test_world_url() -> None:
    assert parse_world_url("tcp://127.0.0.1:3002") == ("127.0.0.1", 3002)
    with pytest.raises(SnapshotError):
        parse_world_url("http://x:1")


# ---------------------------------------------------------------- session
def welcome_for(session: Session) -> WelcomePdu:
    return WelcomePdu(nonce=session.nonce, session_token=b"k" * 16, site=2, application=1,
                      avatar=None, group_plan=PLAN, world_hash="", world_url="tcp://h:1",
                      simulation_time=0.0, heartbeat_interval=1.0, timeout=3.0)


def test_session_trailer_counter_and_mac() -> None:
    session = Session("a", wants_avatar=False, multicast=True, secret=b"s3cret")
    session.join_datagram()
    other = welcome_for(session).replace(nonce=session.nonce + 1)
    assert not session.accept_welcome(other, 0.0)
    assert session.accept_welcome(welcome_for(session), 0.0)
    counters = []
    for _ in range(3):
        datagram = session.heartbeat_datagram(1.0)
        trailer = decode_datagram(datagram)[-1]
        assert isinstance(trailer, AuthTrailerPdu) and trailer.session_token == b"k" * 16
        payload = datagram[: len(datagram) - len(trailer.encode())]
        assert trailer.mac == compute_mac(b"s3cret", b"k" * 16, trailer.counter, payload)
        counters.append(trailer.counter)
    assert counters == [1, 2, 3]
    session.accept_heartbeat(HeartbeatPdu(session_token=b"k" * 16, sequence=1, sent_time=1.0),
                             1.25)
    assert session.rtt == pytest.approx(0.25)
    assert not session.server_lost(4.0) and session.server_lost(4.3)


# ---------------------------------------------------------------- membership
def test_membership_hysteresis() -> None:
    membership = CellMembership(PLAN, view_radius=25.0, margin_cells=0.5)
    first = membership.update((12.0, 12.0, 0.0))
    assert len(first.joins) == 9 and not first.leaves  # 3x3 cells around cell (0, 0)
    assert all(a.startswith("239.255.1.") and p == 3000 for a, p in first.joins)
    assert not membership.update((20.0, 12.0, 0.0))  # moved inside the cell: nothing changes
    crossed = membership.update((26.0, 12.0, 0.0))  # into cell (1, 0): join column 2
    assert len(crossed.joins) == 3 and not crossed.leaves  # column -1 is kept (margin)
    back = membership.update((24.0, 12.0, 0.0))  # back across the border: no flapping
    assert not back
    far = membership.update((45.0, 12.0, 0.0))  # far enough: column -1 goes
    assert len(far.leaves) == 3
    assert len(membership.subscribed()) == 9


def test_group_plan_must_match_pool() -> None:
    assert pool_of(GroupPlan(25.0, "239.255.1.0", 256, 3000)).size == 256
    with pytest.raises(GroupPlanError):
        pool_of(GroupPlan(25.0, "239.255.1.0/24", 100, 3000))
    with pytest.raises(GroupPlanError):
        pool_of(GroupPlan(25.0, "10.0.0.0/24", 256, 3000))


# ---------------------------------------------------------------- stats and chat
def test_rates_over_the_window() -> None:
    meter = RateMeter(window=2.0)
    for i in range(40):
        meter.add(i * 0.05, 2, 100)  # 2 s of 40 PDU/s, 2 kB/s
    pdus, nbytes = meter.rates(2.0)
    assert pdus == pytest.approx(40, rel=0.1) and nbytes == pytest.approx(2000, rel=0.1)
    assert meter.rates(10.0) == (0.0, 0.0)


def test_chat_heard_only_where_auras_overlap() -> None:
    remote = RemoteEntities()
    batch = states(3)
    batch.location[:] = [[0, 0, 0], [15, 0, 0], [30, 0, 0]]
    remote.apply_states(0.0, batch)
    frame = remote.frame(0.0)
    log = ChatLog(aura=10.0)
    line = chat_pdu(EntityId(1, 1, 2), "hi there")
    assert chat_text(line) == "hi there"
    assert log.hear(line, frame, entity_key((1, 1, 1))) is not None  # 15 m < 2 x 10 m
    far = chat_pdu(EntityId(1, 1, 3), "far away")
    assert log.hear(far, frame, entity_key((1, 1, 1))) is None  # 30 m
    assert log.hear(far, frame, None) is not None  # an observer hears everything
    assert [entry.text for entry in log.lines] == ["hi there", "far away"]
    assert log.lines[0].name == "e1"


def test_room_groups_from_the_matched_world() -> None:
    from dve.client.world import file_hash, match_world
    from dve.sim.physics.worldfile import load_default_world

    source = load_default_world().source
    local = match_world(file_hash(source))
    assert local.building is not None, local.note
    assert match_world("f" * 64).building is None
    membership = CellMembership(PLAN, view_radius=25.0, building=local.building)
    indoors = membership.update((5.0, 4.0, 0.5))  # inside a room of the default house
    assert any(address.startswith("239.255.2.") for address, _ in indoors.joins)
    assert not any(address.startswith("239.255.1.") for address, _ in indoors.joins)

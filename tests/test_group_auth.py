"""The multicast group key: wrap and unwrap, the trailer that seals a datagram, the key ring,
the anti-replay window (protocol/group_auth.py), and the server's key schedule
(server/group_keys.py), with property tests for what a forger may try."""

from __future__ import annotations

import os

import pytest
from hypothesis import given
from hypothesis import strategies as st

from dve.client.group_trust import GroupTrust, parse_source
from dve.client.sessions.replay_sources import without_group_trailers
from dve.protocol.auth import compute_mac
from dve.protocol.batch import EntityStateBatch, encode_entity_states
from dve.protocol.bundle import unbundle
from dve.protocol.codec import decode
from dve.protocol.errors import (
    BadGroupKeyWrap,
    GroupAuthError,
    GroupMacMismatch,
    GroupReplay,
    MissingGroupTrailer,
    ProtocolError,
    UnknownGroupKey,
)
from dve.protocol.extension import (
    AuthTrailerPdu,
    EventSequencePdu,
    GroupKeyPdu,
    GroupPlan,
    HeartbeatPdu,
    WelcomePdu,
)
from dve.protocol.group_auth import (
    TRAILER_SIZE,
    WINDOW_BITS,
    GroupKey,
    GroupKeyRing,
    GroupSealer,
    GroupVerifier,
    ReplayWindow,
    key_id_bytes,
    strip_trailer,
    unwrap_key,
    wrap_key,
)
from dve.protocol.pdus import StopFreezePdu
from dve.protocol.session_file import chunk_from_datagrams, index_pdus
from dve.server.app import Server, load_server_world
from dve.server.config import ServerSettings
from dve.server.group_keys import GROUP_KEY_LEAD_S, GroupKeySchedule
from dve.server.publishing import BUNDLE_SIZE

KEY = GroupKey(7, bytes(range(32)))
SECRET = b"correct horse battery"
TOKEN = b"t" * 16
bodies = st.binary(min_size=1, max_size=1400)
counters = st.integers(1, 2**64 - 1)


def _verifier(*keys: GroupKey) -> GroupVerifier:
    ring = GroupKeyRing()
    for key in keys or (KEY,):
        ring.add(key)
    return GroupVerifier(ring)


# --------------------------------------------------------------------------- key wrap


@given(st.binary(min_size=32, max_size=32), st.integers(0, 2**32 - 1), st.binary(max_size=16))
def test_wrap_round_trips_for_its_session_only(key: bytes, key_id: int, token: bytes) -> None:
    wrapped = wrap_key(SECRET, token, key_id, key)
    assert len(wrapped) == 48 and wrapped[:32] != key
    assert unwrap_key(SECRET, token, key_id, wrapped) == key
    for secret, other_token, other_id in ((b"another secret", token, key_id),
                                          (SECRET, token + b"x", key_id),
                                          (SECRET, token, key_id ^ 1)):
        with pytest.raises(BadGroupKeyWrap):
            unwrap_key(secret, other_token, other_id, wrapped)


@given(st.integers(0, 48 * 8 - 1))
def test_any_bit_flip_in_a_wrapped_key_is_refused(bit: int) -> None:
    wrapped = bytearray(wrap_key(SECRET, TOKEN, 3, KEY.key))
    wrapped[bit // 8] ^= 1 << bit % 8
    with pytest.raises(BadGroupKeyWrap):
        unwrap_key(SECRET, TOKEN, 3, bytes(wrapped))


def test_a_wrapped_key_of_the_wrong_size_is_refused() -> None:
    with pytest.raises(BadGroupKeyWrap):
        unwrap_key(SECRET, TOKEN, 3, bytes(47))


# --------------------------------------------------------------------------- the trailer


@given(bodies, counters)
def test_seal_appends_a_standard_auth_trailer_that_opens(body: bytes, counter: int) -> None:
    sealed = GroupSealer(KEY).seal(body, counter)
    assert len(sealed) == len(body) + TRAILER_SIZE and sealed.startswith(body)
    trailer = decode(sealed[len(body):])  # any DIS tool reads it as an AuthTrailer PDU
    assert isinstance(trailer, AuthTrailerPdu)
    assert trailer.session_token == key_id_bytes(KEY.key_id) and trailer.counter == counter
    assert trailer.mac == compute_mac(KEY.key, key_id_bytes(KEY.key_id), counter, body)
    assert _verifier().open(sealed) == body
    assert strip_trailer(sealed) == body


def test_the_trailer_fits_nine_entity_states_in_1400_bytes() -> None:
    assert TRAILER_SIZE == 75
    assert BUNDLE_SIZE // 144 == 9 and 9 * 144 + TRAILER_SIZE <= 1400


@given(bodies, counters, st.data())
def test_any_bit_flip_is_rejected(body: bytes, counter: int, data: st.DataObject) -> None:
    sealed = bytearray(GroupSealer(KEY).seal(body, counter))
    bit = data.draw(st.integers(0, 8 * len(sealed) - 1))
    sealed[bit // 8] ^= 1 << bit % 8
    verifier = _verifier()
    with pytest.raises(GroupAuthError):
        verifier.open(bytes(sealed))
    assert not verifier.windows or verifier.windows[None].highest == 0  # nothing remembered


@given(bodies, counters)
def test_any_replay_is_rejected(body: bytes, counter: int) -> None:
    sealed = GroupSealer(KEY).seal(body, counter)
    verifier = _verifier()
    verifier.open(sealed, "g")
    with pytest.raises(GroupReplay):
        verifier.open(sealed, "g")
    assert verifier.open(sealed, "another group") == body  # a window per group


def test_unknown_key_missing_trailer_and_wrong_key() -> None:
    body = EventSequencePdu(channel=0, sequence=1).encode() + StopFreezePdu(reason=2).encode()
    other = GroupKey(7, bytes(32))
    with pytest.raises(UnknownGroupKey):
        _verifier().open(GroupSealer(GroupKey(8, KEY.key)).seal(body, 1))
    with pytest.raises(MissingGroupTrailer):
        _verifier().open(body)
    with pytest.raises(GroupMacMismatch):  # same id, another key: a forger's own key
        _verifier().open(GroupSealer(other).seal(body, 1))
    assert issubclass(GroupAuthError, ProtocolError)
    assert strip_trailer(body) == body  # nothing to strip


def test_a_trailer_encoded_otherwise_is_not_one() -> None:
    """Only the canonical layout counts: a standard encoder's minimal counter is refused,
    so nothing but the fixed bytes decides where the trailer lies."""
    body = StopFreezePdu(reason=2).encode()
    mac = compute_mac(KEY.key, key_id_bytes(7), 5, body)
    loose = body + AuthTrailerPdu(session_token=key_id_bytes(7), counter=5, mac=mac).encode()
    assert len(unbundle(loose)) == 2
    with pytest.raises(MissingGroupTrailer):
        _verifier().open(loose)


# --------------------------------------------------------------------------- ring and window


def test_ring_keeps_the_two_newest_keys() -> None:
    ring = GroupKeyRing()
    keys = [GroupKey(i, os.urandom(32)) for i in (1, 2, 3)]
    assert ring.add(keys[0]) and not ring.add(keys[0]) and ring.newest == 1
    ring.add(keys[2])
    ring.add(keys[1])
    assert sorted(ring.keys) == [2, 3] and ring.newest == 3
    assert ring.holds(keys[1]) and not ring.holds(keys[0])
    assert not ring.holds(GroupKey(3, bytes(32)))


@given(st.lists(st.integers(1, 5000), min_size=1, max_size=200))
def test_window_accepts_each_counter_once_within_1024_of_the_top(order: list[int]) -> None:
    window = ReplayWindow()
    accepted: set[int] = set()
    for counter in order:
        expected = counter not in accepted and (not accepted
                                                or counter > max(accepted) - WINDOW_BITS)
        try:
            window.check(counter)
        except GroupReplay:
            assert not expected
            continue
        assert expected
        window.accept(counter)
        accepted.add(counter)


def test_window_edges() -> None:
    window = ReplayWindow()
    with pytest.raises(GroupReplay):
        window.check(0)  # counters start at 1
    window.accept(2000)
    window.check(2000 - WINDOW_BITS + 1)  # the oldest still inside
    with pytest.raises(GroupReplay):
        window.check(2000 - WINDOW_BITS)
    window.accept(10**12)  # a jump far ahead clears the bitmap
    assert window.seen == 1 and window.highest == 10**12


# --------------------------------------------------------------------------- the schedule


def test_schedule_announces_the_next_key_then_switches_after_the_lead() -> None:
    made = iter(bytes([i]) * 32 for i in range(1, 10))
    keys = GroupKeySchedule(SECRET, rotation=10.0, random_bytes=lambda n: next(made))
    keys.advance(100.0)
    assert keys.current.key_id == 1 and keys.next is None
    assert keys.updates(TOKEN, 1) == [] and [k.group_key_id for k in keys.updates(TOKEN, 0)] == [1]
    keys.advance(110.0)
    assert keys.next is not None and keys.next.key_id == 2 and keys.current.key_id == 1
    assert [k.group_key_id for k in keys.updates(TOKEN, 1)] == [2]
    assert [k.group_key_id for k in keys.updates(TOKEN, 0)] == [1, 2]
    sealed = keys.seal([b"a" * 20])[0]
    assert _verifier(keys.current).open(sealed) == b"a" * 20  # still the current key
    keys.advance(110.0 + GROUP_KEY_LEAD_S)
    assert keys.current.key_id == 2 and keys.next is None
    update = keys.updates(TOKEN, 1)[0]
    key = GroupKey(2, unwrap_key(SECRET, TOKEN, update.group_key_id, update.group_key))
    assert _verifier(key).open(keys.seal([b"b" * 20])[0]) == b"b" * 20
    keys.advance(119.0)
    assert keys.next is None
    keys.advance(120.0)
    assert keys.next is not None and keys.next.key_id == 3


def test_schedule_counter_rises_across_calls_and_groups() -> None:
    keys = GroupKeySchedule(SECRET, rotation=600.0)
    first = keys.seal([b"x" * 12, b"y" * 12])
    second = keys.seal([b"z" * 12])
    counters = [decode(d[12:]).counter for d in first + second]
    assert counters == [1, 2, 3] and keys.counter == 3


# --------------------------------------------------------------------------- the server


def test_welcome_and_heartbeat_hand_out_the_group_key_only_with_a_secret() -> None:
    loaded, world_hash = load_server_world(None)
    plain = Server(ServerSettings(), loaded, world_hash)
    plain.event_source = "127.0.0.1:4567"
    welcome = plain.clients.join(1, "a", ("127.0.0.1", 1), False, True, 0.0)
    assert (welcome.event_source, welcome.group_key_id, welcome.group_key) == (
        "127.0.0.1:4567", 0, b"")
    assert plain.group_keys is None
    beat = HeartbeatPdu(session_token=welcome.session_token, sequence=1, sent_time=0.0)
    session = plain.sessions.get(welcome.session_token)
    assert [type(p) for p in plain.clients.heartbeat(session, beat)] == [HeartbeatPdu]

    loaded, world_hash = load_server_world(None)
    server = Server(ServerSettings(secret=SECRET.decode()), loaded, world_hash)
    welcome = server.clients.join(1, "a", ("127.0.0.1", 1), False, True, 0.0)
    token = welcome.session_token
    key = unwrap_key(SECRET, token, welcome.group_key_id, welcome.group_key)
    assert GroupKey(welcome.group_key_id, key) == server.group_keys.current
    session = server.sessions.get(token)
    fresh = beat.replace(session_token=token, group_key_id=welcome.group_key_id)
    assert [type(p) for p in server.clients.heartbeat(session, fresh)] == [HeartbeatPdu]
    stale = server.clients.heartbeat(session, fresh.replace(group_key_id=0))
    assert [type(p) for p in stale] == [HeartbeatPdu, GroupKeyPdu]
    assert stale[1].group_key == welcome.group_key


# --------------------------------------------------------------------------- replays


def test_a_replay_strips_the_recorded_group_trailers() -> None:
    """A recording keeps the live trailers; replayed they would no longer verify (and the
    replay's Welcome hands out no key), so the emit path cuts them off."""
    states = encode_entity_states(EntityStateBatch.zeros(9))
    event = EventSequencePdu(channel=0, sequence=4).encode() + StopFreezePdu(reason=2).encode()
    sealer = GroupSealer(KEY)
    sealed_only = sealer.seal(b"", 9)  # a trailer with nothing before it
    rows = [states, sealer.seal(states, 1), sealer.seal(event, 2), event, sealed_only]
    chunk = chunk_from_datagrams((i, 0, 0, 0, 0, d, 0) for i, d in enumerate(rows))
    cut, pdus = without_group_trailers(chunk, index_pdus(chunk))
    assert [cut.datagram(i) for i in range(len(cut))] == [states, states, event, event]
    assert cut.time_ns.tolist() == [0, 1, 2, 3]
    assert len(pdus.record) == 9 + 9 + 2 + 2
    plain = chunk_from_datagrams((i, 0, 0, 0, 0, d, 0) for i, d in enumerate([states, event]))
    assert without_group_trailers(plain, index_pdus(plain))[0] is plain


# --------------------------------------------------------------------------- the client


def _welcome(token: bytes, keys: GroupKeySchedule | None,
             source: str = "127.0.0.1:4000") -> WelcomePdu:
    fields = {}
    if keys is not None:
        update = keys.wrapped(token)
        fields = {"group_key_id": update.group_key_id, "group_key": update.group_key}
    return WelcomePdu(nonce=1, session_token=token, site=2, application=1, avatar=None,
                      group_plan=GroupPlan(25.0, "239.255.1.0/24", 256, 3000),
                      world_hash="0" * 64, world_url="tcp://127.0.0.1:3002",
                      simulation_time=0.0, heartbeat_interval=1.0, timeout=12.0,
                      event_source=source, **fields)


def test_client_trust_follows_the_welcome_and_the_rotation() -> None:
    assert parse_source("127.0.0.1:4000") == ("127.0.0.1", 4000)
    assert parse_source("") is None and parse_source("nonsense") is None
    assert parse_source("h:0") is None and parse_source("h:70000") is None
    keys = GroupKeySchedule(SECRET, rotation=10.0)
    trust = GroupTrust(SECRET)
    trust.welcome(_welcome(TOKEN, keys))
    assert trust.source == ("127.0.0.1", 4000) and trust.newest_key == 1
    first = keys.seal([b"a" * 30, b"b" * 30])
    assert trust.open(first[0], "g") == b"a" * 30
    keys.advance(0.0)
    keys.advance(10.0)  # the next key is announced: the heartbeat's answer
    (update,) = keys.updates(TOKEN, trust.newest_key)
    assert trust.add_key(TOKEN, update.group_key_id, update.group_key)
    assert not trust.add_key(b"another token", update.group_key_id, update.group_key)
    keys.advance(10.0 + GROUP_KEY_LEAD_S)
    assert trust.newest_key == 2 and trust.open(keys.seal([b"c" * 30])[0], "g") == b"c" * 30
    assert trust.open(first[1], "g") == b"b" * 30  # sealed before the switch: still good
    trust.welcome(_welcome(TOKEN, keys))  # a rejoin: same server, windows kept
    with pytest.raises(GroupReplay):
        trust.open(first[1], "g")


def test_client_trust_fails_closed_and_strips_without_a_key() -> None:
    keys = GroupKeySchedule(SECRET, rotation=10.0)
    sealed = keys.seal([b"x" * 30])[0]
    wrong = GroupTrust(b"not the secret")
    wrong.welcome(_welcome(TOKEN, keys))
    with pytest.raises(UnknownGroupKey):
        wrong.open(sealed, "g")
    for trust, welcome in ((GroupTrust(None), _welcome(TOKEN, keys, "")),
                           (GroupTrust(SECRET), _welcome(TOKEN, None))):  # a replay's
        trust.welcome(welcome)
        assert trust.open(sealed, "g") == b"x" * 30 and trust.newest_key == 0
    assert GroupTrust(None).source is None

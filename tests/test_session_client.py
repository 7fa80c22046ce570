"""The client's session machine (dve.protocol.session.client), driven with bytes and times
only: Join, challenge, Welcome, heartbeats, retries; any datagram sequence is digested."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.protocol.bundle import unbundle
from dve.protocol.codec import decode_datagram
from dve.protocol.extension import (
    GroupPlan,
    HeartbeatPdu,
    JoinChallengePdu,
    JoinPdu,
    WelcomePdu,
)
from dve.protocol.session.auth import trailer_of
from dve.protocol.session.client import (
    ClientSession,
    Echo,
    JoinRetry,
    Other,
    SendJoin,
    SessionNotJoined,
    Welcomed,
)

TOKEN = b"t" * 16


def welcome(nonce: int, token: bytes = TOKEN) -> WelcomePdu:
    return WelcomePdu(nonce=nonce, session_token=token, site=2, application=1, avatar=None,
                      group_plan=GroupPlan(cell_size=25.0, group_base="239.255.1.0",
                                           group_count=16, port=3000),
                      world_hash="0" * 64, world_url="tcp://127.0.0.1:1",
                      simulation_time=0.0, heartbeat_interval=1.0, timeout=3.0)


def test_join_challenge_welcome_heartbeat_leave() -> None:
    session = ClientSession("a", wants_avatar=False, multicast=True)
    first = session.join(wall=100.0, nonce=7)
    (join,) = decode_datagram(first)
    assert isinstance(join, JoinPdu) and join.nonce == 7 and join.cookie == b""
    assert session.heartbeat_due(0.0, 100.0) is None  # nothing before the Welcome
    with pytest.raises(SessionNotJoined):
        session.leave(100.0)

    (event,) = session.receive_datagram(JoinChallengePdu(nonce=7, cookie=b"c" * 16).encode(),
                                        0.1)
    assert isinstance(event, SendJoin)
    (again,) = decode_datagram(event.datagram)
    assert again.nonce == 7 and again.cookie == b"c" * 16

    assert session.receive_datagram(welcome(8).encode(), 0.2) == []  # another client's
    assert session.rejects["welcome_unasked"] == 1
    assert session.receive_datagram(welcome(7).encode(), 0.3) == [Welcomed(welcome(7))]
    assert session.receive_datagram(JoinChallengePdu(nonce=7, cookie=b"d" * 16).encode(),
                                    0.3) == []  # joined: a late challenge answers nothing

    beat = session.heartbeat_due(0.3, 100.0)  # due at once: it ends the pending state
    assert beat is not None and session.heartbeat_due(0.5, 100.0) is None
    assert session.heartbeat_due(1.3, 101.0) is not None
    trailer = trailer_of(unbundle(beat)[-1])
    assert trailer is not None and trailer.counter == 1
    echo = HeartbeatPdu(session_token=TOKEN, sequence=1, sent_time=0.3)
    assert session.receive(echo, 0.55) == Echo(pytest.approx(0.25))
    assert not session.server_lost(3.5) and session.server_lost(3.6)

    session.forget()
    assert session.heartbeat_due(9.0, 109.0) is None
    (rejoin,) = decode_datagram(session.join(wall=110.0))
    assert rejoin.previous_token == TOKEN  # the server ends the old session at once


def test_join_retry_backs_off_only_while_unanswered() -> None:
    retry = JoinRetry(now=0.0, timeout=None, retry=1.0, backoff_max=4.0)
    sends = []
    for tick in range(200):
        now = tick * 0.1
        if retry.due(now):
            retry.sent(now)
            sends.append(round(now, 1))
        if tick == 150:
            retry.answered(now)
    assert sends[:5] == [0.0, 1.0, 3.0, 7.0, 11.0]  # 1, 2, 4, then capped at 4
    assert 15.0 in sends  # the answer is sent at once, not after the back-off

    once = JoinRetry(now=0.0, timeout=2.5, retry=1.0)
    assert once.due(0.0) and not once.expired(2.4) and once.expired(2.5)
    once.sent(0.0)
    assert once.wake_at() == 1.0 and not once.due(0.5)


PDUS = st.one_of(
    st.builds(lambda n: welcome(n).encode(), st.integers(0, 3)),
    st.builds(lambda n, c: JoinChallengePdu(nonce=n, cookie=c).encode(),
              st.integers(0, 3), st.binary(min_size=16, max_size=16)),
    st.builds(lambda t, s: HeartbeatPdu(session_token=t, sequence=s, sent_time=0.0).encode(),
              st.sampled_from([TOKEN, b"x" * 16]), st.integers(0, 5)),
    st.binary(max_size=64),
)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["join", "receive", "beat", "forget"]), PDUS),
                max_size=30))
def test_any_datagram_sequence_gives_events_or_counted_rejects(steps) -> None:
    session = ClientSession("a", wants_avatar=True, multicast=True, secret=b"s")
    now = 0.0
    for action, data in steps:
        now += 0.25
        if action == "join":
            session.join(now, nonce=1)
        elif action == "beat":
            session.heartbeat_due(now, now)
        elif action == "forget":
            session.forget()
        else:
            before = sum(session.rejects.values())
            events = session.receive_datagram(data, now)
            assert events or sum(session.rejects.values()) > before or not data
            assert all(isinstance(e, Welcomed | SendJoin | Echo | Other) for e in events)
        welcomed = session.welcome
        assert welcomed is None or welcomed.nonce == session.nonce

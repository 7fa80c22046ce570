"""The control port's one receive machine (protocol/session/receive.py): bytes, source and
time in, one verdict out; the server and the replayer dispatch what it accepts."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from dve.protocol.extension import HeartbeatPdu, JoinPdu, StatusRequestPdu
from dve.protocol.session.auth import RateLimit, sign
from dve.protocol.session.receive import Accepted, Anonymous, ControlReceiver, Rejected

SOURCE = ("127.0.0.1", 4000)
TOKEN = b"t" * 16


@dataclass
class FakeSession:
    counter: int = 0
    last_seen: float = 0.0
    address: tuple[str, int] = ("", 0)
    limit: RateLimit = field(default_factory=lambda: RateLimit(100.0, 1e6, 0.0))
    pending: bool = True


@dataclass
class Table:
    sessions: dict[bytes, FakeSession] = field(default_factory=dict)
    promoted: list[FakeSession] = field(default_factory=list)

    def get(self, token: bytes) -> FakeSession | None:
        return self.sessions.get(token)

    def promote(self, session: FakeSession) -> None:
        session.pending = False
        self.promoted.append(session)


def beat(sequence: int = 1) -> bytes:
    return HeartbeatPdu(session_token=TOKEN, sequence=sequence, sent_time=0.0).encode()


def setup(secret: bytes | None = None, limit: RateLimit | None = None
          ) -> tuple[ControlReceiver, Table, FakeSession]:
    table, session = Table(), FakeSession()
    table.sessions[TOKEN] = session
    return ControlReceiver(table, secret, (lambda body: limit) if limit else None), table, session


@pytest.mark.parametrize("secret", [None, b"key"])
def test_a_signed_datagram_is_accepted_and_its_session_follows(secret: bytes | None) -> None:
    receiver, table, session = setup(secret)
    verdict = receiver.receive(sign(beat() + beat(2), TOKEN, 5, secret), SOURCE, 3.0)
    assert isinstance(verdict, Accepted) and verdict.session is session
    assert [p.sequence for p in verdict.pdus] == [1, 2]
    assert (session.counter, session.last_seen, session.address) == (5, 3.0, SOURCE)
    assert table.promoted == [session]


def test_rejects_name_their_reason_and_leave_the_session_alone() -> None:
    receiver, _, session = setup(b"key")
    assert receiver.receive(sign(beat(), b"x" * 16, 1, b"key"), SOURCE, 1.0) == Rejected(
        "unknown_token")
    assert receiver.receive(sign(beat(), TOKEN, 1, b"wrong"), SOURCE, 1.0) == Rejected(
        "bad_mac")
    assert session.counter == 0 and session.address == ("", 0)
    assert isinstance(receiver.receive(sign(beat(), TOKEN, 1, b"key"), SOURCE, 1.0), Accepted)
    assert receiver.receive(sign(beat(), TOKEN, 1, b"key"), SOURCE, 1.0) == Rejected("replay")


def test_rate_limit_after_authentication() -> None:
    receiver, _, session = setup()
    session.limit = RateLimit(2.0, 1e6, 0.0)  # one datagram: heartbeat + trailer
    assert isinstance(receiver.receive(sign(beat(), TOKEN, 1, None), SOURCE, 0.0), Accepted)
    assert receiver.receive(sign(beat(), TOKEN, 2, None), SOURCE, 0.0) == Rejected(
        "rate_limited")
    assert session.counter == 1


def test_malformed_keeps_the_protocol_error() -> None:
    receiver, _, _ = setup()
    verdict = receiver.receive(sign(beat()[:-3], TOKEN, 1, None), SOURCE, 0.0)
    assert isinstance(verdict, Rejected) and verdict.reason == "malformed"
    assert verdict.error is not None


def test_anonymous_datagrams() -> None:
    join = JoinPdu(client_name="a", nonce=1).encode()
    receiver, _, _ = setup()
    assert receiver.receive(join, SOURCE, 0.0) == Anonymous(JoinPdu(client_name="a", nonce=1))
    assert receiver.receive(join + join, SOURCE, 0.0) == Rejected("anonymous_bundle")
    keyed, _, _ = setup(b"key")
    assert keyed.receive(join, SOURCE, 0.0) == Rejected("missing_trailer")
    assert isinstance(keyed.receive(sign(join, b"", 1, b"key"), SOURCE, 0.0), Anonymous)
    limited, _, _ = setup(limit=RateLimit(1.0, 1e6, 0.0))
    status = StatusRequestPdu(nonce=1).encode()
    assert isinstance(limited.receive(status, SOURCE, 0.0), Anonymous)
    assert limited.receive(status, SOURCE, 0.0) == Rejected("rate_limited_anonymous")

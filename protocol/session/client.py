"""The client's side of a session as a state machine: Join until Welcome (answering the
server's JoinChallenge), the AuthTrailer on every later datagram, heartbeats, the server's
silence and Leave (docs/SESSION_PROTOCOL.md, "Session" and "Authentication").

Sans-I/O: every call takes the caller's times, ``now`` (a monotonic clock: liveness,
heartbeats, retries) and, where a PDU is built, ``wall`` (seconds since the epoch: the
absolute DIS timestamp every PDU carries, "Timestamps" there). It gives back the bytes to
send and events; the caller owns the socket and the clock, and polls the deadlines
(:meth:`ClientSession.heartbeat_due`, :class:`JoinRetry`). The client library
(``dve.client.session``), the recorder and the test fakes all drive this one machine.

Joining takes one or two round trips: a Join without the server's cookie is answered by a
JoinChallenge, and the Join is repeated (same nonce) with the cookie copied in. A Join
after a lost session names that session's token (``previous_token``) so the server ends
it at once instead of keeping a zombie.
"""

from __future__ import annotations

import collections
import math
import secrets
from collections.abc import Sequence
from dataclasses import dataclass

from dve.protocol.auth import sign
from dve.protocol.codec import AnyPdu, decode_datagram
from dve.protocol.errors import ProtocolError
from dve.protocol.extension import (
    HeartbeatPdu,
    JoinChallengePdu,
    JoinPdu,
    LeavePdu,
    WelcomePdu,
)
from dve.protocol.header import PduHeader, dis_timestamp, with_timestamp
from dve.protocol.late_join_request import snapshot_request

#: The nonce is a msgpack integer; 63 bits keep it a plain signed int everywhere.
NONCE_BITS = 63


class SessionNotJoined(Exception):
    """A datagram for the server was asked for before a Welcome arrived."""


def join_bytes(join: JoinPdu, secret: bytes | None) -> bytes:
    """A Join as sent: with a shared secret even the Join proves it (an AuthTrailer with the
    empty token, counter 0 and a mac over the whole Join, its cookie included)."""
    encoded = join.encode()
    return encoded if secret is None else sign(encoded, b"", 0, secret, join.header.timestamp)


def wall_timestamp(wall: float) -> int:
    """``wall`` (seconds since the epoch) as an absolute DIS timestamp (UTC past the hour)."""
    return dis_timestamp(wall % 3600.0, absolute=True)


@dataclass(frozen=True)
class Welcomed:
    """The Welcome that answers the Join in flight: the session is joined."""

    welcome: WelcomePdu


@dataclass(frozen=True)
class SendJoin:
    """The server's JoinChallenge answered: send ``datagram`` (the Join with its cookie)
    at once, and repeat it on retries."""

    datagram: bytes


@dataclass(frozen=True)
class Echo:
    """The server echoed one of our heartbeats; ``rtt`` is the round trip."""

    rtt: float


@dataclass(frozen=True)
class Other:
    """A PDU that is not the session machine's (the caller's to handle)."""

    pdu: AnyPdu


ClientEvent = Welcomed | SendJoin | Echo | Other


class JoinRetry:
    """When a Join in flight is (re)sent and when it gives up, as deadlines to poll.

    The first send is due at once, each later one ``retry`` seconds after the one before
    (with ``backoff_max``, twice the previous wait up to ``backoff_max`` after a send that
    nothing answered: a rejoin may wait long for a restarted server without hammering its
    port); an answered challenge makes the next send due at once. ``timeout`` None: never
    give up.
    """

    def __init__(self, now: float, timeout: float | None, retry: float,
                 backoff_max: float | None = None) -> None:
        self.timeout = timeout
        self.deadline = math.inf if timeout is None else now + timeout
        self.backoff_max = backoff_max
        self.wait = retry
        self.next_send = now
        self._sent = False
        self._answered = False

    def expired(self, now: float) -> bool:
        return now >= self.deadline

    def due(self, now: float) -> bool:
        """Whether a send is due now; the caller then sends and calls :meth:`sent`."""
        return now >= self.next_send and not self.expired(now)

    def sent(self, now: float) -> None:
        if self._sent and not self._answered and self.backoff_max is not None:
            self.wait = min(self.backoff_max, 2 * self.wait)
        self._sent, self._answered = True, False
        self.next_send = now + self.wait

    def answered(self, now: float) -> None:
        """A challenge came back: send its answer at once, without back-off."""
        self._answered = True
        self.next_send = now

    def wake_at(self) -> float:
        """When the caller should look again (the next send or the time-out)."""
        return min(self.next_send, self.deadline)


class ClientSession:
    """Session state: the Join's nonce, the Welcome, the trailer counter, round-trip time,
    the next heartbeat; ``rejects`` counts datagrams and PDUs that answered nothing."""

    def __init__(self, name: str, wants_avatar: bool, multicast: bool,
                 secret: bytes | None = None) -> None:
        self.name = name
        self.wants_avatar = wants_avatar
        self.multicast = multicast
        self.secret = secret
        self.nonce = 0
        self.welcome: WelcomePdu | None = None
        self._join: JoinPdu | None = None
        #: The token of the last Welcome taken: a repeated one keeps its counters.
        self._last_token = b""
        #: The token of the session lost last (named in the next Join), b"" if none.
        self.previous_token = b""
        self.counter = 0
        self.snapshot_counter = 0
        self.heartbeat_sequence = 0
        self.rtt: float | None = None
        self.last_heard = 0.0
        self.next_heartbeat = math.inf
        self.rejects: collections.Counter[str] = collections.Counter()

    # ---------------------------------------------------------------- join
    def join(self, wall: float, nonce: int | None = None) -> bytes:
        """A Join with a fresh nonce; repeat the *same* bytes on retries (same Welcome back)
        until a challenge asks for its answer instead (:class:`SendJoin`)."""
        self.nonce = secrets.randbits(NONCE_BITS) if nonce is None else nonce
        self.welcome = None
        self.next_heartbeat = math.inf
        self._join = JoinPdu(header=PduHeader(timestamp=wall_timestamp(wall)),
                             client_name=self.name, nonce=self.nonce,
                             wants_avatar=self.wants_avatar, multicast=self.multicast,
                             previous_token=self.previous_token)
        return join_bytes(self._join, self.secret)

    def answer_challenge(self, challenge: JoinChallengePdu) -> bytes | None:
        """The Join repeated with the server's cookie (same nonce); None when the challenge
        answers no Join of ours (another nonce, or we are joined already)."""
        if self._join is None or challenge.nonce != self.nonce or self.welcome is not None:
            return None
        return join_bytes(self._join.replace(cookie=challenge.cookie), self.secret)

    def accept_welcome(self, welcome: WelcomePdu, now: float) -> bool:
        """Take a Welcome that answers our Join; False for another client's or a stale one.
        The first heartbeat is due at once (it ends the session's pending state). The
        counters restart with a new session only: a Join repeated with its nonce is
        welcomed into the same session, whose counters the server still holds."""
        if self._join is None or welcome.nonce != self.nonce or self.welcome is not None:
            return False
        self.welcome = welcome
        self.previous_token = b""
        if welcome.session_token != self._last_token:
            self._last_token = welcome.session_token
            self.counter = 0
            self.snapshot_counter = 0
            self.heartbeat_sequence = 0
        self.rtt = None
        self.last_heard = now
        self.next_heartbeat = now
        return True

    @property
    def joined(self) -> bool:
        return self.welcome is not None

    @property
    def token(self) -> bytes:
        if self.welcome is None:
            raise SessionNotJoined("no Welcome yet: join the server first")
        return self.welcome.session_token

    # ---------------------------------------------------------------- hearing back
    def receive(self, pdu: AnyPdu, now: float) -> ClientEvent | None:
        """One PDU from the server: an event, :class:`Other` for what is not the session's,
        None (counted in ``rejects``) for a Welcome or challenge that answers nothing."""
        if isinstance(pdu, WelcomePdu):
            if self.accept_welcome(pdu, now):
                return Welcomed(pdu)
            self.rejects["welcome_unasked"] += 1
            return None
        if isinstance(pdu, JoinChallengePdu):
            answer = self.answer_challenge(pdu)
            if answer is None:
                self.rejects["challenge_unasked"] += 1
                return None
            return SendJoin(answer)
        if isinstance(pdu, HeartbeatPdu):
            if not self.accept_heartbeat(pdu, now):
                self.rejects["echo_unasked"] += 1
                return None
            assert self.rtt is not None
            return Echo(self.rtt)
        return Other(pdu)

    def receive_datagram(self, data: bytes, now: float) -> list[ClientEvent]:
        """A unicast datagram from the server, whole: it proves the server alive; an
        undecodable one gives no event (counted as ``undecodable``)."""
        try:
            pdus = decode_datagram(data)
        except ProtocolError:
            self.rejects["undecodable"] += 1
            return []
        self.heard(now)
        return [event for pdu in pdus if (event := self.receive(pdu, now)) is not None]

    def heard(self, now: float) -> None:
        """Anything unicast from the server proves it is alive."""
        self.last_heard = now

    def accept_heartbeat(self, echo: HeartbeatPdu, now: float) -> bool:
        """The server's echo of one of our heartbeats: its sent_time gives the round trip."""
        if self.welcome is None or echo.session_token != self.welcome.session_token:
            return False
        self.last_heard = now
        self.rtt = max(0.0, now - echo.sent_time)
        return True

    def silent_for(self, now: float) -> float:
        return now - self.last_heard

    def server_lost(self, now: float) -> bool:
        """True when the server has been silent for its own time-out."""
        return self.welcome is not None and self.silent_for(now) > self.welcome.timeout

    def forget(self) -> None:
        """The server stopped or dropped us: the token is void until the next Welcome, which
        the next Join asks for naming this token (the server ends that session at once)."""
        if self.welcome is not None:
            self.previous_token = self.welcome.session_token
        self.welcome = None
        self.next_heartbeat = math.inf

    # ---------------------------------------------------------------- sending
    def seal(self, pdus: Sequence[bytes], wall: float) -> bytes:
        """One datagram: the encoded PDUs, stamped ``wall``, followed by this session's
        AuthTrailer (its counter rises strictly: the server drops replays)."""
        stamp = wall_timestamp(wall)
        payload = b"".join(with_timestamp(pdu, stamp) for pdu in pdus)
        token = self.token
        self.counter += 1
        return sign(payload, token, self.counter, self.secret, stamp)

    def heartbeat(self, now: float, wall: float, group_key_id: int = 0) -> bytes:
        """A heartbeat now (``sent_time`` ``now``: its echo gives the round trip)."""
        self.heartbeat_sequence += 1
        pdu = HeartbeatPdu(session_token=self.token, sequence=self.heartbeat_sequence,
                           sent_time=now, group_key_id=group_key_id)
        return self.seal([pdu.encode()], wall)

    def heartbeat_due(self, now: float, wall: float, group_key_id: int = 0) -> bytes | None:
        """The heartbeat to send when one is due (one per the Welcome's interval from the
        Welcome on), else None."""
        if self.welcome is None or now < self.next_heartbeat:
            return None
        self.next_heartbeat = now + self.welcome.heartbeat_interval
        return self.heartbeat(now, wall, group_key_id)

    def leave(self, wall: float, reason: str = "") -> bytes:
        return self.seal([LeavePdu(session_token=self.token, reason=reason).encode()], wall)

    def snapshot_request(self) -> bytes:
        """The late-join request frame's payload: the token, signed with a fresh counter
        when a secret is configured (:mod:`dve.protocol.late_join_request`)."""
        self.snapshot_counter += 1
        return snapshot_request(self.token, self.snapshot_counter, self.secret)

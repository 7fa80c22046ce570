"""One session with the server: Join/Welcome, Heartbeat, Leave and the AuthTrailer.

Sans-I/O: this object builds the datagrams and digests the answers; :mod:`.client` moves
them over the control socket. Every client→server datagram after Welcome ends with an
AuthTrailer whose counter rises strictly (the server drops replays), with an HMAC when a
shared secret is configured (docs/SESSION_PROTOCOL.md, "Authentication"). Every PDU it
sends carries the wall clock (an injected ``clock``, ``time.time`` by default) as an
absolute DIS timestamp ("Timestamps" there).

Joining takes one or two round trips: the server answers a Join without its cookie with a
JoinChallenge, and the client repeats the Join (same nonce) with the cookie copied in
(:meth:`Session.answer_challenge`). A Join after a lost session names that session's token
(``previous_token``), so the server ends it at once instead of keeping a zombie.
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Callable, Sequence

from dve.client.errors import ClientError
from dve.client.group_trust import GroupTrust
from dve.protocol.auth import sign
from dve.protocol.extension import (
    GroupKeyPdu,
    HeartbeatPdu,
    JoinChallengePdu,
    JoinPdu,
    LeavePdu,
    WelcomePdu,
)
from dve.protocol.header import PduHeader, dis_timestamp, with_timestamp
from dve.protocol.late_join_request import snapshot_request

#: The nonce is a msgpack integer; 63 bits keep it a plain signed int everywhere.
_NONCE_BITS = 63


class NotJoined(ClientError):
    """A datagram for the server was asked for before a Welcome arrived."""


def join_bytes(join: JoinPdu, secret: bytes | None) -> bytes:
    """A Join as sent: with a shared secret even the Join proves it (an AuthTrailer with the
    empty token, counter 0 and a mac over the whole Join, its cookie included)."""
    encoded = join.encode()
    return encoded if secret is None else sign(encoded, b"", 0, secret, join.header.timestamp)


class Session:
    """Session state: the Join's nonce, the Welcome, the trailer counter, round-trip time."""

    def __init__(self, name: str, wants_avatar: bool, multicast: bool,
                 secret: bytes | None = None, clock: Callable[[], float] = time.time) -> None:
        self.name = name
        self.clock = clock
        self.wants_avatar = wants_avatar
        self.multicast = multicast
        self.secret = secret
        self.nonce = 0
        self.welcome: WelcomePdu | None = None
        self._join: JoinPdu | None = None
        #: The token of the session lost last (named in the next Join), b"" if none.
        self.previous_token = b""
        self.counter = 0
        self.snapshot_counter = 0
        self.heartbeat_sequence = 0
        self.rtt: float | None = None
        self.last_heard = 0.0
        #: The event source and group keys of the Welcome (what multicast is believed).
        self.trust = GroupTrust(secret)

    # ---------------------------------------------------------------- join
    def join_datagram(self) -> bytes:
        """A Join with a fresh nonce; repeat the *same* bytes on retries (same Welcome back)
        until a challenge asks for :meth:`answer_challenge`'s instead."""
        self.nonce = secrets.randbits(_NONCE_BITS)
        self.welcome = None
        self._join = JoinPdu(header=PduHeader(timestamp=self.timestamp()),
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
        """Take a Welcome that answers our Join; False for another client's or a stale one."""
        if welcome.nonce != self.nonce or self.welcome is not None:
            return False
        self.welcome = welcome
        self.trust.welcome(welcome)
        self.previous_token = b""
        self.counter = 0
        self.snapshot_counter = 0
        self.heartbeat_sequence = 0
        self.rtt = None
        self.last_heard = now
        return True

    @property
    def joined(self) -> bool:
        return self.welcome is not None

    @property
    def token(self) -> bytes:
        if self.welcome is None:
            raise NotJoined("no Welcome yet: join the server first")
        return self.welcome.session_token

    # ---------------------------------------------------------------- sending
    def timestamp(self) -> int:
        """Now as an absolute DIS timestamp (UTC past the hour, low bit 1)."""
        return dis_timestamp(self.clock() % 3600.0, absolute=True)

    def seal(self, pdus: Sequence[bytes]) -> bytes:
        """One datagram: the encoded PDUs, stamped now, followed by this session's
        AuthTrailer."""
        stamp = self.timestamp()
        payload = b"".join(with_timestamp(pdu, stamp) for pdu in pdus)
        token = self.token
        self.counter += 1
        return sign(payload, token, self.counter, self.secret, stamp)

    def heartbeat_datagram(self, now: float) -> bytes:
        self.heartbeat_sequence += 1
        pdu = HeartbeatPdu(session_token=self.token, sequence=self.heartbeat_sequence,
                           sent_time=now, group_key_id=self.trust.newest_key)
        return self.seal([pdu.encode()])

    def accept_group_key(self, pdu: GroupKeyPdu) -> bool:
        """The next group key (a heartbeat's answer), unwrapped with this session's token."""
        return self.welcome is not None and self.trust.add_key(
            self.welcome.session_token, pdu.group_key_id, pdu.group_key)

    def snapshot_request(self) -> bytes:
        """The late-join request frame's payload: the token, signed with a fresh counter
        when a secret is configured (:mod:`dve.protocol.late_join_request`)."""
        self.snapshot_counter += 1
        return snapshot_request(self.token, self.snapshot_counter, self.secret)

    def leave_datagram(self, reason: str = "") -> bytes:
        return self.seal([LeavePdu(session_token=self.token, reason=reason).encode()])

    # ---------------------------------------------------------------- hearing back
    def heard(self, now: float) -> None:
        """Anything unicast from the server proves it is alive."""
        self.last_heard = now

    def accept_heartbeat(self, echo: HeartbeatPdu, now: float) -> None:
        """The server's echo of one of our heartbeats: its sent_time gives the round trip."""
        if self.welcome is None or echo.session_token != self.welcome.session_token:
            return
        self.last_heard = now
        self.rtt = max(0.0, now - echo.sent_time)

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

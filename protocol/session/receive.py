"""The control port's receive rules, once: unbundle → trailer → token → verify → rate limit
→ decode, as a pure machine (datagram bytes, source address and ``now`` in; one verdict
out). The server and the replayer's stand-in server dispatch what it accepts; neither
repeats the steps.

A datagram with a session token is authenticated before anything else about it is read
(so a forged one cannot use up the session's budget), then rate limited, then decoded; the
session's counter, last-heard time and address follow only an authenticated datagram.
One without a token is *anonymous*: a single PDU (Join, StatusRequest), under the shared
budget its caller picks and, with a secret, verified against counter -1.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from dve.protocol.address import Address
from dve.protocol.bundle import unbundle
from dve.protocol.codec import AnyPdu, decode
from dve.protocol.errors import ProtocolError
from dve.protocol.session.auth import AuthRejected, RateLimit, trailer_of, verify


class SessionLookup(Protocol):
    """Sessions by token; ``promote`` marks one heard from (no longer pending). A session
    has ``counter``, ``last_seen``, ``address``, ``limit`` (a :class:`RateLimit`) and,
    where sessions start pending, ``pending``."""

    def get(self, token: bytes) -> Any: ...

    def promote(self, session: Any) -> None: ...


@dataclass(slots=True)  # not frozen: one is made per datagram, and frozen init is slow
class Accepted:
    """An authenticated session datagram: its session and its decoded PDUs, in order."""

    session: Any
    pdus: list[AnyPdu]


@dataclass(slots=True)
class Anonymous:
    """A datagram without a session: its one decoded PDU (Join or StatusRequest, checked
    by the caller)."""

    pdu: AnyPdu


@dataclass(slots=True)
class Rejected:
    """A refused datagram: ``reason`` is the reject counter's label; ``error`` is the
    :class:`ProtocolError` behind a ``malformed`` one (the caller names it its way)."""

    reason: str
    error: ProtocolError | None = None


Verdict = Accepted | Anonymous | Rejected


class ControlReceiver:
    """Judges control datagrams against a session table; holds no socket and no clock.

    ``anonymous_limit`` picks the shared budget of a token-less datagram from its body's
    parts (None: no budget); ``secret`` is the shared HMAC key, or None.
    """

    def __init__(self, sessions: SessionLookup, secret: bytes | None = None,
                 anonymous_limit: Callable[[list[memoryview]], RateLimit | None] | None = None,
                 ) -> None:
        self.sessions = sessions
        self.secret = secret
        self.anonymous_limit = anonymous_limit

    def receive(self, data: bytes, address: Address, now: float) -> Verdict:
        """The verdict on one datagram from ``address`` at ``now``."""
        try:
            parts = unbundle(data)
            trailer = trailer_of(parts[-1])
            signed = memoryview(data)[:len(data) - len(parts[-1])]
            if trailer is None or trailer.session_token == b"":
                return self._anonymous(parts, trailer is not None, trailer, signed, data, now)
            session = self.sessions.get(trailer.session_token)
            if session is None:
                raise AuthRejected("unknown_token")
            # authenticate first, so forged datagrams cannot use up the session's budget
            verify(trailer, signed, session.counter, self.secret)
            if not session.limit.allow(len(parts), len(data), now):
                raise AuthRejected("rate_limited")
            session.counter, session.last_seen, session.address = trailer.counter, now, address
            if getattr(session, "pending", False):
                self.sessions.promote(session)
            return Accepted(session, [decode(part) for part in parts[:-1]])
        except AuthRejected as exc:
            return Rejected(exc.reason)
        except ProtocolError as exc:
            return Rejected("malformed", exc)

    def _anonymous(self, parts: list[memoryview], has_trailer: bool, trailer: Any,
                   signed: memoryview, data: bytes, now: float) -> Anonymous:
        body = parts[:-1] if has_trailer else parts
        limit = self.anonymous_limit(body) if self.anonymous_limit is not None else None
        if limit is not None and not limit.allow(len(parts), len(data), now):
            raise AuthRejected("rate_limited_anonymous")
        if len(body) != 1:
            raise AuthRejected("anonymous_bundle")
        if self.secret is not None:
            if trailer is None:
                raise AuthRejected("missing_trailer")
            verify(trailer, signed, -1, self.secret)
        return Anonymous(decode(body[0]))

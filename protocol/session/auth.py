"""Client datagram authentication (AuthTrailer, optional HMAC) and per-client rate limits,
for every receiver of client datagrams (the server, the replayer's stand-in server).

The trailer's rule is in :mod:`dve.protocol.auth`. The counter is checked even without a
secret, so a replayed datagram is dropped either way; with a secret a forged one is too.
Time is an argument (sans-I/O): the buckets refill by the ``now`` their caller passes.
"""

from __future__ import annotations

import hmac

from dve.protocol.auth import MAC_SIZE, compute_mac, sign
from dve.protocol.codec import decode
from dve.protocol.extension import EXTENSION_FAMILY, AuthTrailerPdu

__all__ = ["MAX_TRAILER_SIZE", "AuthRejected", "RateLimit", "TokenBucket", "sign", "trailer_of",
           "verify"]


class AuthRejected(Exception):
    """A datagram failed authentication; ``reason`` is the metrics label."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


#: An AuthTrailer is about 90 bytes (header, token, counter, mac); anything of its type
#: above this is refused before a byte of it is decoded.
MAX_TRAILER_SIZE = 128
#: The longest session token and the mac sizes a trailer may carry.
MAX_TOKEN_SIZE = 16
_MAC_SIZES = (0, MAC_SIZE)


def trailer_of(last_part: memoryview) -> AuthTrailerPdu | None:
    """The AuthTrailer that ends a datagram, None when its last PDU is something else.

    Read first and strictly, since it decides everything after it: bounded size, the exact
    field set (the codec refuses unknown and missing fields), a token of at most 16 bytes,
    a mac of 0 or 16 and a counter that fits its u64. Raises only :class:`AuthRejected` or
    :class:`~dve.protocol.errors.ProtocolError`; the PDUs before it are decoded only once
    its mac verified.
    """
    if last_part[2] != AuthTrailerPdu.PDU_TYPE or last_part[3] != EXTENSION_FAMILY:
        return None
    if len(last_part) > MAX_TRAILER_SIZE:
        raise AuthRejected("oversize_trailer")
    pdu = decode(last_part)
    if not isinstance(pdu, AuthTrailerPdu):
        return None
    if (len(pdu.session_token) > MAX_TOKEN_SIZE or len(pdu.mac) not in _MAC_SIZES
            or not 0 <= pdu.counter < 2**64):
        raise AuthRejected("bad_trailer")
    return pdu


def verify(trailer: AuthTrailerPdu, body: memoryview, last_counter: int,
           secret: bytes | None) -> None:
    """Raise AuthRejected for a replayed counter or a wrong mac."""
    if trailer.counter <= last_counter:
        raise AuthRejected("replay")
    if secret is not None:
        expected = compute_mac(secret, trailer.session_token, trailer.counter, body)
        if not hmac.compare_digest(expected, trailer.mac):
            raise AuthRejected("bad_mac")


class TokenBucket:
    """Allows ``rate`` units per second with bursts up to one second's worth."""

    def __init__(self, rate: float, now: float) -> None:
        self.rate = rate
        self.level = rate
        self.updated = now

    def available(self, now: float) -> float:
        """What could be spent at ``now`` (refilled since the last call)."""
        self.level = min(self.rate, self.level + (now - self.updated) * self.rate)
        self.updated = now
        return self.level

    def take(self, amount: float, now: float) -> bool:
        """Spend ``amount`` if available; False (nothing spent) when over the limit."""
        if amount > self.available(now):
            return False
        self.level -= amount
        return True


class RateLimit:
    """PDUs per second and bytes per second for one sender."""

    def __init__(self, pdus: float, nbytes: float, now: float) -> None:
        self.pdus = TokenBucket(pdus, now)
        self.bytes = TokenBucket(nbytes, now)

    def allow(self, n_pdus: int, n_bytes: int, now: float) -> bool:
        return self.bytes.take(n_bytes, now) and self.pdus.take(n_pdus, now)

    def retune(self, pdus: float, nbytes: float) -> None:
        self.pdus.rate, self.bytes.rate = pdus, nbytes

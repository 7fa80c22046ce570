"""Client datagram authentication (AuthTrailer, optional HMAC) and per-client rate limits.

The trailer's rule is in :mod:`dve.protocol.auth`. The counter is checked even without a
secret, so a replayed datagram is dropped either way; with a secret a forged one is too.
"""

from __future__ import annotations

import hmac

from dve.protocol.auth import compute_mac, sign
from dve.protocol.codec import decode
from dve.protocol.extension import EXTENSION_FAMILY, AuthTrailerPdu

__all__ = ["AuthRejected", "RateLimit", "TokenBucket", "sign", "trailer_of", "verify"]


class AuthRejected(Exception):
    """A datagram failed authentication; ``reason`` is the metrics label."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def trailer_of(last_part: memoryview) -> AuthTrailerPdu | None:
    """The AuthTrailer that ends a datagram, None when its last PDU is something else."""
    if last_part[2] != AuthTrailerPdu.PDU_TYPE or last_part[3] != EXTENSION_FAMILY:
        return None
    pdu = decode(last_part)
    return pdu if isinstance(pdu, AuthTrailerPdu) else None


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

    def take(self, amount: float, now: float) -> bool:
        """Spend ``amount`` if available; False (nothing spent) when over the limit."""
        self.level = min(self.rate, self.level + (now - self.updated) * self.rate)
        self.updated = now
        if amount > self.level:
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

"""Client datagram authentication and per-client rate limits: the session protocol's
:mod:`dve.protocol.session.auth`, under the name the server's modules and tools import."""

from __future__ import annotations

from dve.protocol.session.auth import (
    MAX_TRAILER_SIZE,
    AuthRejected,
    RateLimit,
    TokenBucket,
    sign,
    trailer_of,
    verify,
)

__all__ = ["MAX_TRAILER_SIZE", "AuthRejected", "RateLimit", "TokenBucket", "sign", "trailer_of",
           "verify"]

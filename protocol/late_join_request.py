"""The late-join snapshot request both ends follow (docs/SESSION_PROTOCOL.md, "Late join").

Without a shared secret the request frame holds the 16-byte session token. With one, the
token alone proves nothing (it travels in the clear in the Welcome), so the frame holds
token || counter (u64 BE) || mac, mac = :func:`dve.protocol.auth.compute_mac` over the
context :data:`SNAPSHOT_CONTEXT`, and the counter rises strictly per session (its own
counter, apart from the datagrams'): a captured request cannot be replayed. A server with
a secret refuses the bare-token form. Sans-I/O: bytes in, bytes out.
"""

from __future__ import annotations

import hmac
import struct
from dataclasses import dataclass

from dve.protocol.auth import MAC_SIZE, compute_mac

TOKEN_SIZE = 16
SNAPSHOT_CONTEXT = b"dve-snapshot"
_COUNTER = struct.Struct(">Q")
SIGNED_SIZE = TOKEN_SIZE + _COUNTER.size + MAC_SIZE


class SnapshotRequestError(ValueError):
    """A request frame that does not authenticate; ``reason`` is the metrics label."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class SnapshotRequest:
    """Whose snapshot is asked for; ``counter`` is 0 without a secret."""

    token: bytes
    counter: int = 0


def snapshot_request(token: bytes, counter: int, secret: bytes | None) -> bytes:
    """The request frame's payload for a session (``counter`` is ignored without a secret)."""
    if secret is None:
        return token
    return token + _COUNTER.pack(counter) + compute_mac(secret, token, counter,
                                                        SNAPSHOT_CONTEXT)


def parse_snapshot_request(payload: bytes, secret: bytes | None) -> SnapshotRequest:
    """The request's token (and counter); raises :class:`SnapshotRequestError` when a
    server with a secret gets a bare token, a malformed frame or a wrong mac."""
    if secret is None:
        return SnapshotRequest(bytes(payload))
    if len(payload) != SIGNED_SIZE:
        raise SnapshotRequestError("snapshot_unsigned")
    token = bytes(payload[:TOKEN_SIZE])
    (counter,) = _COUNTER.unpack_from(payload, TOKEN_SIZE)
    expected = compute_mac(secret, token, counter, SNAPSHOT_CONTEXT)
    if not hmac.compare_digest(expected, bytes(payload[TOKEN_SIZE + _COUNTER.size:])):
        raise SnapshotRequestError("snapshot_bad_mac")
    return SnapshotRequest(token, counter)

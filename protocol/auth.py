"""The AuthTrailer rule both ends follow (docs/SESSION_PROTOCOL.md, "Authentication").

The trailer is a datagram's last PDU: the session token, a strictly increasing counter and
``mac`` = the first 16 bytes of HMAC-SHA256(secret, token || counter u64 BE || the bytes
before the trailer), empty when no secret is configured. Sans-I/O: bytes in, bytes out.
"""

from __future__ import annotations

import hashlib
import hmac
import struct

from dve.protocol.extension import AuthTrailerPdu
from dve.protocol.header import PduHeader

MAC_SIZE = 16
_COUNTER = struct.Struct(">Q")


def compute_mac(secret: bytes, token: bytes, counter: int, body: bytes | memoryview) -> bytes:
    """The trailer's mac for the datagram bytes before the trailer."""
    mac = hmac.new(secret, token + _COUNTER.pack(counter), hashlib.sha256)
    mac.update(body)
    return mac.digest()[:MAC_SIZE]


def sign(body: bytes, token: bytes, counter: int, secret: bytes | None,
         timestamp: int = 0) -> bytes:
    """``body`` with its AuthTrailer appended (what a client sends), stamped ``timestamp``
    (the DIS timestamp of the PDUs before it)."""
    mac = compute_mac(secret, token, counter, body) if secret else b""
    return body + AuthTrailerPdu(header=PduHeader(timestamp=timestamp), session_token=token,
                                 counter=counter, mac=mac).encode()

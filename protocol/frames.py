"""Length-prefixed frames of the TCP late-join snapshot (docs/SESSION_PROTOCOL.md).

Each frame is a 4-byte big-endian length followed by that many bytes; an empty frame
ends the answer. Both the server (writing) and the client (reading) use this one rule.
"""

from __future__ import annotations

import struct

#: The frame's length prefix.
FRAME_LENGTH = struct.Struct(">I")


def frame(payload: bytes) -> bytes:
    """``payload`` with its length prefix."""
    return FRAME_LENGTH.pack(len(payload)) + payload

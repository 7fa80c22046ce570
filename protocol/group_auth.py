"""Multicast authentication under a group key (docs/SESSION_PROTOCOL.md, "Multicast
authentication"): the key's wrap for one session, the trailer that seals a datagram, and
the receiver's check against a small key ring and an anti-replay window.

With a shared secret the server seals every multicast datagram with an AuthTrailer PDU:
``session_token`` is the group key id (u32 BE), ``counter`` the server's multicast counter
(one for all groups, strictly increasing) and ``mac`` =
:func:`dve.protocol.auth.compute_mac` (group key, key id bytes, counter, the bytes before
the trailer). The trailer is written in one canonical layout (the counter always as a
msgpack uint64), so it has a fixed size (:data:`TRAILER_SIZE`) and a receiver finds and
checks it from the datagram's last bytes without decoding anything before the mac holds.
Group keys reach clients wrapped for their session (Welcome, GroupKey PDU), so only a
holder of the secret and that session's token can read one.

Sans-I/O: bytes in, bytes out; the caller keeps the clock.
"""

from __future__ import annotations

import hashlib
import hmac
import struct
from dataclasses import dataclass

from dve.protocol.auth import MAC_SIZE
from dve.protocol.errors import (
    BadGroupKeyWrap,
    GroupAuthError,
    GroupMacMismatch,
    GroupReplay,
    MissingGroupTrailer,
    UnknownGroupKey,
)
from dve.protocol.extension import AuthTrailerPdu

__all__ = [
    "GROUP_KEY_SIZE",
    "TRAILER_SIZE",
    "WINDOW_BITS",
    "WRAPPED_KEY_SIZE",
    "GroupAuthError",
    "GroupKey",
    "GroupKeyRing",
    "GroupSealer",
    "GroupVerifier",
    "ReplayWindow",
    "key_id_bytes",
    "strip_trailer",
    "unwrap_key",
    "wrap_key",
]

GROUP_KEY_SIZE = 32
WRAPPED_KEY_SIZE = GROUP_KEY_SIZE + MAC_SIZE
#: Counters a receiver still accepts below the highest it has seen (IPsec's window).
WINDOW_BITS = 1024
_KEY_ID = struct.Struct(">I")
_COUNTER = struct.Struct(">Q")
_WRAP_LABEL = b"dve-group-key"
_CHECK_LABEL = b"dve-group-key-check"

# The canonical trailer, built by the real encoder: a 4-byte token and the largest counter
# (msgpack then always spends 8 bytes on it) mark where the variable fields lie.
_TEMPLATE = AuthTrailerPdu(session_token=bytes(4), counter=2**64 - 1, mac=bytes(MAC_SIZE)).encode()
TRAILER_SIZE = len(_TEMPLATE)
_KEY_AT = _TEMPLATE.index(b"\xc4\x04" + bytes(4)) + 2
_COUNTER_AT = _TEMPLATE.index(b"\xcf" + b"\xff" * 8) + 1
_MAC_AT = TRAILER_SIZE - MAC_SIZE
_TRAILER_TYPE = AuthTrailerPdu.PDU_TYPE
assert _KEY_AT + 4 < _COUNTER_AT and _COUNTER_AT + 8 < _MAC_AT  # the fields' order
#: The header's timestamp (bytes 4-7) is left out: a trailer carries the timestamp of the
#: PDU that starts its datagram.
_STAMP_AT = 4
_FIXED = ((0, _TEMPLATE[:_STAMP_AT]), (_STAMP_AT + 4, _TEMPLATE[_STAMP_AT + 4:_KEY_AT]),
          (_KEY_AT + 4, _TEMPLATE[_KEY_AT + 4:_COUNTER_AT]),
          (_COUNTER_AT + 8, _TEMPLATE[_COUNTER_AT + 8:_MAC_AT]))


def key_id_bytes(key_id: int) -> bytes:
    """A key id as the trailer's token carries it (u32 big-endian)."""
    return _KEY_ID.pack(key_id)


def _pad(secret: bytes, token: bytes, key_id: int) -> bytes:
    return hmac.digest(secret, _WRAP_LABEL + token + key_id_bytes(key_id), hashlib.sha256)


def _check(secret: bytes, token: bytes, key_id: int, ciphertext: bytes) -> bytes:
    return hmac.digest(secret, _CHECK_LABEL + token + key_id_bytes(key_id) + ciphertext,
                       hashlib.sha256)[:MAC_SIZE]


def wrap_key(secret: bytes, token: bytes, key_id: int, key: bytes) -> bytes:
    """``key`` for the session ``token``: XOR with a pad only the secret's holder can make
    for this session and key id, and a check over the result (48 bytes)."""
    if len(key) != GROUP_KEY_SIZE:
        raise ValueError(f"a group key has {GROUP_KEY_SIZE} bytes, not {len(key)}")
    ciphertext = bytes(a ^ b for a, b in zip(key, _pad(secret, token, key_id), strict=True))
    return ciphertext + _check(secret, token, key_id, ciphertext)


def unwrap_key(secret: bytes, token: bytes, key_id: int, wrapped: bytes) -> bytes:
    """The group key inside ``wrapped``; :class:`BadGroupKeyWrap` unless its check holds
    (a wrong secret, another session's wrap or altered bytes)."""
    if len(wrapped) != WRAPPED_KEY_SIZE:
        raise BadGroupKeyWrap(f"wrapped group key of {len(wrapped)} bytes, "
                              f"not {WRAPPED_KEY_SIZE}")
    ciphertext, check = wrapped[:GROUP_KEY_SIZE], wrapped[GROUP_KEY_SIZE:]
    if not hmac.compare_digest(check, _check(secret, token, key_id, ciphertext)):
        raise BadGroupKeyWrap(f"group key {key_id} does not unwrap for this session")
    return bytes(a ^ b for a, b in zip(ciphertext, _pad(secret, token, key_id), strict=True))


@dataclass(frozen=True)
class GroupKey:
    """One group key and its id."""

    key_id: int
    key: bytes

    def __post_init__(self) -> None:
        if not 0 <= self.key_id < 2**32:
            raise ValueError(f"group key id {self.key_id} outside u32")
        if len(self.key) != GROUP_KEY_SIZE:
            raise ValueError(f"a group key has {GROUP_KEY_SIZE} bytes, not {len(self.key)}")

    @property
    def id_bytes(self) -> bytes:
        return key_id_bytes(self.key_id)


class GroupSealer:
    """Seals (and checks) datagrams under one key. The HMAC state after the key and key id
    is kept and copied per datagram, so a mac costs the hash of its bytes and little else."""

    def __init__(self, key: GroupKey) -> None:
        self.key = key
        self._base = hmac.new(key.key, key.id_bytes, hashlib.sha256)
        self._head = _TEMPLATE[:_KEY_AT] + key.id_bytes + _TEMPLATE[_KEY_AT + 4:_COUNTER_AT]
        self._middle = _TEMPLATE[_COUNTER_AT + 8:_MAC_AT]

    def mac(self, counter: int, body: bytes | memoryview) -> bytes:
        """``compute_mac(key, key_id_bytes, counter, body)``, from the kept state."""
        mac = self._base.copy()
        mac.update(_COUNTER.pack(counter))
        mac.update(body)
        return mac.digest()[:MAC_SIZE]

    def seal(self, body: bytes, counter: int) -> bytes:
        """``body`` with its trailer appended; the trailer's header takes the timestamp of
        the PDU ``body`` starts with."""
        head = self._head
        stamp = body[_STAMP_AT:_STAMP_AT + 4] if len(body) >= _STAMP_AT + 4 else bytes(4)
        return b"".join((body, head[:_STAMP_AT], stamp, head[_STAMP_AT + 4:],
                         _COUNTER.pack(counter), self._middle, self.mac(counter, body)))


def _trailer_fields(datagram: bytes | memoryview) -> tuple[int, int, bytes] | None:
    """(key id, counter, mac) of the canonical trailer ending ``datagram``, None if its
    last bytes are not one (the fixed parts are compared, nothing is decoded)."""
    if len(datagram) <= TRAILER_SIZE or datagram[-TRAILER_SIZE + 2] != _TRAILER_TYPE:
        return None  # the common case without a secret: one byte looked at
    tail = bytes(datagram[-TRAILER_SIZE:])
    for at, fixed in _FIXED:
        if not tail.startswith(fixed, at):
            return None
    body = len(datagram) - TRAILER_SIZE
    stamp = (bytes(datagram[_STAMP_AT:_STAMP_AT + 4]) if body >= _STAMP_AT + 4
             else bytes(4))
    if tail[_STAMP_AT:_STAMP_AT + 4] != stamp:  # a trailer repeats its datagram's stamp
        return None
    return (_KEY_ID.unpack_from(tail, _KEY_AT)[0], _COUNTER.unpack_from(tail, _COUNTER_AT)[0],
            tail[_MAC_AT:])


def strip_trailer(datagram: bytes) -> bytes:
    """``datagram`` without a group trailer, unchecked (for receivers without a secret and
    for replays of recorded traffic, whose trailers no longer verify)."""
    if _trailer_fields(datagram) is None:
        return datagram
    return datagram[:-TRAILER_SIZE]


class ReplayWindow:
    """The highest counter seen and a bitmap of the :data:`WINDOW_BITS` below it (RFC 4303
    §3.4.3): each counter is accepted once; older than the window is refused."""

    def __init__(self, bits: int = WINDOW_BITS) -> None:
        self.bits = bits
        self._mask = (1 << bits) - 1
        self.highest = 0
        self.seen = 1  # bit i: highest - i was accepted (counter 0 is never valid)

    def check(self, counter: int) -> None:
        """Raise :class:`GroupReplay` for a counter already accepted or too old."""
        if counter > self.highest:
            return
        behind = self.highest - counter
        if behind >= self.bits:
            raise GroupReplay(f"counter {counter} is {behind} behind the window's top")
        if self.seen >> behind & 1:
            raise GroupReplay(f"counter {counter} seen before")

    def accept(self, counter: int) -> None:
        """Mark ``counter`` as seen (after its mac verified)."""
        if counter > self.highest:
            shift = counter - self.highest
            self.seen = 1 if shift >= self.bits else (self.seen << shift | 1) & self._mask
            self.highest = counter
        else:
            self.seen |= 1 << (self.highest - counter)


class GroupKeyRing:
    """The group keys a receiver holds: the newest two by id (the current one and the one
    before it, or the announced next one and the current one)."""

    SIZE = 2

    def __init__(self) -> None:
        self.keys: dict[int, GroupSealer] = {}

    def add(self, key: GroupKey) -> bool:
        """Hold ``key``; False if it was held already (same id and bytes)."""
        if self.holds(key):
            return False
        self.keys[key.key_id] = GroupSealer(key)
        for old in sorted(self.keys)[:-self.SIZE]:
            del self.keys[old]
        return True

    def holds(self, key: GroupKey) -> bool:
        held = self.keys.get(key.key_id)
        return held is not None and held.key == key

    @property
    def newest(self) -> int:
        """The id of the newest key held, 0 when none."""
        return max(self.keys, default=0)


class GroupVerifier:
    """Checks sealed datagrams: trailer present, key held, counter fresh, mac right.

    One replay window per ``stream`` (the group a datagram came to): the server's one
    counter rises across all groups, and each group's datagrams arrive in that order on
    their own socket, while sockets are read in no particular order among themselves.
    """

    def __init__(self, ring: GroupKeyRing | None = None) -> None:
        self.ring = ring if ring is not None else GroupKeyRing()
        self.windows: dict[object, ReplayWindow] = {}

    def open(self, datagram: bytes, stream: object = None) -> bytes:
        """The datagram's bytes before its trailer, once all checks pass; otherwise a
        :class:`GroupAuthError` subclass (``reason``: missing_trailer, unknown_key,
        replay, bad_mac), and nothing is remembered."""
        fields = _trailer_fields(datagram)
        if fields is None:
            raise MissingGroupTrailer("multicast datagram without a group trailer")
        key_id, counter, mac = fields
        key = self.ring.keys.get(key_id)
        if key is None:
            raise UnknownGroupKey(f"group key {key_id} is not held")
        window = self.windows.get(stream)
        if window is None:
            window = self.windows[stream] = ReplayWindow()
        window.check(counter)
        body = datagram[:-TRAILER_SIZE]
        if not hmac.compare_digest(mac, key.mac(counter, body)):
            raise GroupMacMismatch(f"bad mac under group key {key_id}")
        window.accept(counter)
        return body

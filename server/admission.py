"""Admission before a session exists: a stateless return-routability cookie, used once.

A Join from an address that has not proved it receives what is sent to it gets a
:class:`~dve.protocol.extension.JoinChallengePdu` and costs the server nothing else: no
session, no slot, no memory (the cookie is recomputed, not stored). This is DTLS's
HelloVerifyRequest and QUIC's Retry: a spoofed or one-shot Join never holds a slot, and a
Join captured on the wire is useless from another address or after the cookie's lifetime.

cookie = issued (u32 BE, whole seconds of the server's monotonic clock)
         || HMAC-SHA256(key, ip || port u16 || nonce u64 || issued)[:16]

``key`` is 32 random bytes per server process, so cookies die with it. A cookie is valid
for :data:`COOKIE_LIFETIME_S` seconds, and makes at most one session: the used ones are kept
(bounded, each until it expires) in :class:`UsedCookies`.

Sans-I/O: the caller passes ``now`` (the monotonic clock the cookie's time is read from).
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import secrets
import struct
from collections import deque

from dve.protocol.transport import Address

#: Seconds a cookie stays valid (a client repeats its Join within one round trip).
COOKIE_LIFETIME_S = 10
COOKIE_KEY_SIZE = 32
_MAC_SIZE = 16
_ISSUED = struct.Struct(">I")
COOKIE_SIZE = _ISSUED.size + _MAC_SIZE
_PORT_NONCE = struct.Struct(">HQ")
#: Used cookies remembered at once. Joins share the anonymous budget (200/s), so at most
#: about 200 x 11 s are live; beyond this bound admissions are refused, never forgotten.
MAX_USED_COOKIES = 4096


class Cookies:
    """Issues and checks Join cookies with one per-process key."""

    def __init__(self, key: bytes | None = None) -> None:
        self._key = key if key is not None else secrets.token_bytes(COOKIE_KEY_SIZE)

    def _mac(self, address: Address, nonce: int, issued: int) -> bytes:
        ip = ipaddress.ip_address(address[0]).packed
        message = ip + _PORT_NONCE.pack(address[1], nonce & 0xFFFF_FFFF_FFFF_FFFF)
        return hmac.new(self._key, message + _ISSUED.pack(issued),
                        hashlib.sha256).digest()[:_MAC_SIZE]

    def issue(self, address: Address, nonce: int, now: float) -> bytes:
        """The cookie for a Join with ``nonce`` from ``address`` at ``now``."""
        issued = int(now) & 0xFFFF_FFFF
        return _ISSUED.pack(issued) + self._mac(address, nonce, issued)

    def valid(self, cookie: bytes, address: Address, nonce: int, now: float) -> bool:
        """True for a cookie this process issued to ``address`` for ``nonce`` within the
        lifetime; False for an empty, malformed, forged, foreign or expired one."""
        if len(cookie) != COOKIE_SIZE:
            return False
        (issued,) = _ISSUED.unpack_from(cookie)
        age = (int(now) - issued) & 0xFFFF_FFFF  # u32 seconds wrap after 136 years
        if age > COOKIE_LIFETIME_S:
            return False
        return hmac.compare_digest(cookie[_ISSUED.size:], self._mac(address, nonce, issued))


class UsedCookies:
    """The replay cache: cookies that already made a session, until they expire."""

    def __init__(self, limit: int = MAX_USED_COOKIES) -> None:
        self.limit = limit
        self._expires: dict[bytes, float] = {}
        self._order: deque[bytes] = deque()

    def __len__(self) -> int:
        return len(self._expires)

    def _prune(self, now: float) -> None:
        while self._order and self._expires[self._order[0]] <= now:
            del self._expires[self._order.popleft()]

    def admissible(self, cookie: bytes, now: float) -> bool:
        """False when ``cookie`` made a session already, or the cache is full."""
        self._prune(now)
        return cookie not in self._expires and len(self._expires) < self.limit

    def add(self, cookie: bytes, now: float) -> None:
        """Remember ``cookie`` (call after :meth:`admissible`) until it cannot be valid."""
        self._expires[cookie] = now + COOKIE_LIFETIME_S + 1.0
        self._order.append(cookie)

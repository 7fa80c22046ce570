"""Client sessions: Join → Welcome, heartbeats, leave and time-out.

A session is keyed by its random 16-byte token (what every later datagram carries) and by
the Join nonce, so a repeated Join (the Welcome was lost) gets the same Welcome again.
"""

from __future__ import annotations

import secrets
from collections.abc import Iterator
from dataclasses import dataclass, field

from dve.protocol.extension import WelcomePdu
from dve.protocol.transport import Address

from .auth import RateLimit

FIRST_CLIENT_SITE = 2
TOKEN_SIZE = 16


class SessionLimitError(RuntimeError):
    """No client site ids are left."""


@dataclass
class Session:
    """One joined client."""

    token: bytes
    nonce: int
    name: str
    address: Address
    site: int
    application: int
    avatar: int | None  # world id of its avatar body
    multicast: bool
    last_seen: float
    limit: RateLimit
    welcome: WelcomePdu | None = None
    counter: int = 0  # last AuthTrailer counter accepted
    owned: set[int] = field(default_factory=set)  # world ids of objects it owns
    hands: dict[int, int] = field(default_factory=dict)  # tracker sensor -> hand body
    #: Global group ids of its last Interest PDU: what a relayed observer gets by unicast.
    interest_groups: frozenset[int] = frozenset()


class SessionTable:
    """Sessions by token and by nonce; hands out client site ids once."""

    def __init__(self) -> None:
        self._by_token: dict[bytes, Session] = {}
        self._by_nonce: dict[tuple[Address, int], Session] = {}
        self._next_site = FIRST_CLIENT_SITE

    def __len__(self) -> int:
        return len(self._by_token)

    def __iter__(self) -> Iterator[Session]:
        return iter(list(self._by_token.values()))

    def get(self, token: bytes) -> Session | None:
        return self._by_token.get(token)

    def by_nonce(self, address: Address, nonce: int) -> Session | None:
        return self._by_nonce.get((address, nonce))

    def create(self, nonce: int, name: str, address: Address, multicast: bool, now: float,
               limit: RateLimit) -> Session:
        if self._next_site > 65534:
            raise SessionLimitError("all client site ids are used")
        session = Session(secrets.token_bytes(TOKEN_SIZE), nonce, name, address,
                          self._next_site, 1, None, multicast, now, limit)
        self._next_site += 1
        self._by_token[session.token] = session
        self._by_nonce[(address, nonce)] = session
        return session

    def drop(self, session: Session) -> None:
        self._by_token.pop(session.token, None)
        self._by_nonce.pop((session.address, session.nonce), None)

    def expired(self, now: float, timeout: float) -> list[Session]:
        """Sessions silent for longer than ``timeout``."""
        return [s for s in self._by_token.values() if now - s.last_seen > timeout]

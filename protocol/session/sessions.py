"""Client sessions: Join → Welcome, heartbeats, leave and time-out.

A session is keyed by its random 16-byte token (what every later datagram carries) and by
the address and nonce of its Join, so a repeated Join (the Welcome was lost) gets the same
Welcome again. The Join's address is kept apart from the session's current address (which
follows its datagrams), so dropping a session that moved still finds its nonce entry.

A session is *pending* from its Welcome until its first authenticated datagram: pending
sessions time out sooner and the oldest makes room for a new Join (see ``Server.join``),
so Joins that are never followed up cannot hold slots. Site ids are recycled through an
:class:`~.id_pool.IdPool` after the DIS time-out.
"""

from __future__ import annotations

import secrets
from collections.abc import Iterator
from dataclasses import dataclass, field

from dve.protocol.address import Address
from dve.protocol.extension import WelcomePdu
from dve.protocol.late_join_request import TOKEN_SIZE
from dve.protocol.session.auth import RateLimit, TokenBucket
from dve.protocol.session.id_pool import IdPool

FIRST_CLIENT_SITE = 2
LAST_CLIENT_SITE = 65534
#: Seconds a left session's site id rests before reuse: the DIS entity time-out
#: (2.4 heartbeats of 5 s), after which no receiver still holds the old client.
DEFAULT_SITE_QUARANTINE = 12.0


class SessionLimitError(RuntimeError):
    """No session can be made: the server is full or no client site id is free."""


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
    #: Bytes/s its Nacks may bring back (made at its first Nack; ServerSettings).
    recovery: TokenBucket | None = None
    #: Where its Join came from (its nonce entry's key; ``address`` follows its datagrams).
    join_address: Address = ("", 0)
    #: Welcomed but no authenticated datagram yet (see the module docstring).
    pending: bool = True
    snapshot_counter: int = 0  # last snapshot request counter accepted (with a secret)


class SessionTable:
    """Sessions by token and by Join address and nonce; the pending ones oldest first;
    client site ids recycled after ``site_quarantine`` seconds."""

    def __init__(self, site_quarantine: float = DEFAULT_SITE_QUARANTINE) -> None:
        self._by_token: dict[bytes, Session] = {}
        self._by_nonce: dict[tuple[Address, int], Session] = {}
        self._pending: dict[bytes, Session] = {}  # insertion order: oldest first
        self._sites = IdPool(FIRST_CLIENT_SITE, LAST_CLIENT_SITE, site_quarantine)

    def __len__(self) -> int:
        return len(self._by_token)

    def __iter__(self) -> Iterator[Session]:
        return iter(list(self._by_token.values()))

    def get(self, token: bytes) -> Session | None:
        return self._by_token.get(token)

    @property
    def pending_count(self) -> int:
        return len(self._pending)

    def oldest_pending(self) -> Session | None:
        return next(iter(self._pending.values()), None)

    def promote(self, session: Session) -> None:
        """The session sent an authenticated datagram: it is no longer pending."""
        session.pending = False
        self._pending.pop(session.token, None)

    def by_nonce(self, address: Address, nonce: int) -> Session | None:
        return self._by_nonce.get((address, nonce))

    def create(self, nonce: int, name: str, address: Address, multicast: bool, now: float,
               limit: RateLimit) -> Session:
        site = self._sites.take(now)
        if site is None:
            raise SessionLimitError("no client site id is free")
        session = Session(secrets.token_bytes(TOKEN_SIZE), nonce, name, address,
                          site, 1, None, multicast, now, limit, join_address=address)
        self._by_token[session.token] = session
        self._by_nonce[(address, nonce)] = session
        self._pending[session.token] = session
        return session

    def drop(self, session: Session, now: float | None = None) -> None:
        """Forget a session; its site rests from ``now`` (default: when it was last
        heard). Dropping it twice is harmless."""
        if self._by_token.pop(session.token, None) is None:
            return
        self._by_nonce.pop((session.join_address, session.nonce), None)
        self._pending.pop(session.token, None)
        self._sites.give_back(session.site, session.last_seen if now is None else now)

    def expired(self, now: float, timeout: float,
                pending_timeout: float | None = None) -> list[Session]:
        """Sessions silent for longer than ``timeout``, and pending ones (no authenticated
        datagram since their Welcome) older than ``pending_timeout``."""
        out = [s for s in self._by_token.values() if now - s.last_seen > timeout]
        if pending_timeout is not None:
            out += [s for s in self._pending.values()
                    if timeout >= now - s.last_seen > pending_timeout]
        return out

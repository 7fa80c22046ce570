"""What a client believes on its multicast groups (docs/SESSION_PROTOCOL.md, "Multicast
authentication").

Every multicast datagram must come from the address the Welcome names as the server's
``event_source`` (the control address when it names none), so nobody else's datagrams on
the groups count. With a shared secret and a Welcome that hands out a group key, each
datagram must also carry a valid group trailer (:mod:`dve.protocol.group_auth`): key held,
counter fresh in its group's window, mac right. Without a secret a trailer, if any, is
stripped unchecked: the multicast fabric is then trusted, as DIS and HLA assume.

Sans-I/O: the client's receive loop asks :meth:`GroupTrust.open` about each datagram.
"""

from __future__ import annotations

from dve.protocol.errors import BadGroupKeyWrap
from dve.protocol.extension import WelcomePdu
from dve.protocol.group_auth import (
    GroupKey,
    GroupVerifier,
    strip_trailer,
    unwrap_key,
)
from dve.protocol.transport import Address


def parse_source(text: str) -> Address | None:
    """``HOST:PORT`` as an address; None when empty or not one."""
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        return None
    return host, int(port)


class GroupTrust:
    """The event source and group keys of the current session, and their checks."""

    def __init__(self, secret: bytes | None) -> None:
        self.secret = secret
        self.source: Address | None = None  # None: the server's control address
        self.verifier: GroupVerifier | None = None  # None: nothing to verify

    def welcome(self, welcome: WelcomePdu) -> None:
        """Take the Welcome's event source and group key. The replay windows survive a
        rejoin to the same server (the same key again); a new key starts afresh."""
        self.source = parse_source(welcome.event_source)
        if self.secret is None or not welcome.group_key:
            self.verifier = None  # no secret, or a server without one (a replay)
            return
        try:
            key = GroupKey(welcome.group_key_id, unwrap_key(
                self.secret, welcome.session_token, welcome.group_key_id, welcome.group_key))
        except BadGroupKeyWrap:  # fail closed: no key, every datagram counts as unknown_key
            self.verifier = GroupVerifier()
            return
        if self.verifier is None or not self.verifier.ring.holds(key):
            self.verifier = GroupVerifier()
        self.verifier.ring.add(key)

    def add_key(self, token: bytes, key_id: int, wrapped: bytes) -> bool:
        """A GroupKey PDU's key, unwrapped for ``token`` (held from now on, if it was not
        already); False if it is not for us."""
        if self.secret is None or self.verifier is None:
            return False
        try:
            key = GroupKey(key_id, unwrap_key(self.secret, token, key_id, wrapped))
        except BadGroupKeyWrap:
            return False
        self.verifier.ring.add(key)
        return True

    @property
    def newest_key(self) -> int:
        """The newest group key id held (what heartbeats name), 0 when none."""
        return 0 if self.verifier is None else self.verifier.ring.newest

    def open(self, datagram: bytes, group: object) -> bytes:
        """The datagram's PDUs without the trailer, once verified where a key is held;
        raises a :class:`~dve.protocol.errors.GroupAuthError` otherwise."""
        if self.verifier is None:
            return strip_trailer(datagram)
        return self.verifier.open(datagram, group)

"""One session with the server, for the client library: the protocol's session machine
(:class:`dve.protocol.session.client.ClientSession`: Join/Welcome, Heartbeat, Leave and the
AuthTrailer) with this process's wall clock and its multicast trust.

Every PDU it sends carries the wall clock (an injected ``clock``, ``time.time`` by default)
as an absolute DIS timestamp (docs/SESSION_PROTOCOL.md, "Timestamps"); :mod:`.client`
moves the datagrams over the control socket and passes its own monotonic ``now``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

from dve.client.errors import ClientError
from dve.client.group_trust import GroupTrust
from dve.protocol.extension import GroupKeyPdu, WelcomePdu
from dve.protocol.session.client import ClientSession, SessionNotJoined, join_bytes, wall_timestamp

__all__ = ["NotJoined", "Session", "join_bytes"]


class NotJoined(ClientError, SessionNotJoined):
    """A datagram for the server was asked for before a Welcome arrived."""


class Session(ClientSession):
    """The session machine with a wall ``clock`` and the Welcome's group trust."""

    def __init__(self, name: str, wants_avatar: bool, multicast: bool,
                 secret: bytes | None = None, clock: Callable[[], float] = time.time) -> None:
        super().__init__(name, wants_avatar, multicast, secret)
        self.clock = clock
        #: The event source and group keys of the Welcome (what multicast is believed).
        self.trust = GroupTrust(secret)

    @property
    def token(self) -> bytes:
        try:
            return super().token
        except SessionNotJoined as exc:
            raise NotJoined(str(exc)) from None

    def timestamp(self) -> int:
        """Now as an absolute DIS timestamp (UTC past the hour, low bit 1)."""
        return wall_timestamp(self.clock())

    def join_datagram(self) -> bytes:
        """A Join with a fresh nonce (:meth:`ClientSession.join`)."""
        return self.join(self.clock())

    def accept_welcome(self, welcome: WelcomePdu, now: float) -> bool:
        if not super().accept_welcome(welcome, now):
            return False
        self.trust.welcome(welcome)
        return True

    def seal(self, pdus: Sequence[bytes], wall: float | None = None) -> bytes:
        return super().seal(pdus, self.clock() if wall is None else wall)

    def heartbeat_datagram(self, now: float) -> bytes:
        return self.heartbeat(now, self.clock(), self.trust.newest_key)

    def heartbeat_datagram_due(self, now: float) -> bytes | None:
        """The heartbeat to send now when one is due, else None."""
        return self.heartbeat_due(now, self.clock(), self.trust.newest_key)

    def leave_datagram(self, reason: str = "") -> bytes:
        return self.leave(self.clock(), reason)

    def accept_group_key(self, pdu: GroupKeyPdu) -> bool:
        """The next group key (a heartbeat's answer), unwrapped with this session's token."""
        return self.welcome is not None and self.trust.add_key(
            self.welcome.session_token, pdu.group_key_id, pdu.group_key)

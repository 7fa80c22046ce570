"""The control port's inbound path: size check, rate limit, authentication, decode, dispatch.

The receive rules themselves (unbundle, trailer, token, verify, rate limit, decode) are the
session protocol's :class:`~dve.protocol.session.receive.ControlReceiver`; this module
admits and dispatches what it accepts. Malformed or hostile input never raises out of here:
every rejection is counted by reason and logged at most once per reason every few seconds,
and an exception nobody foresaw becomes the reject ``unexpected_<ExceptionType>`` instead
of ending the daemon. Before a session exists only Join and StatusRequest are accepted,
under one shared rate limit, so a flood of strangers cannot crowd out joined clients (each
has its own bucket).

Admission (:mod:`.admission`): a Join without a valid cookie gets a JoinChallenge and
changes nothing; only the Join that echoes the cookie makes a session, so a spoofed source
never gets one. With a secret the Join's trailer is verified over all of its bytes, cookie
included, before the Join is decoded. A session's datagrams are dispatched in order until
one of them ends it (Leave): nothing after that acts for a session that is gone.
"""

from __future__ import annotations

from dve.protocol.codec import AnyPdu
from dve.protocol.errors import EncodeError
from dve.protocol.extension import (
    AvatarControlPdu,
    HapticStatePdu,
    HeartbeatPdu,
    InterestPdu,
    JoinChallengePdu,
    JoinPdu,
    LeavePdu,
    NackPdu,
    StatusRequestPdu,
    TrackerStatePdu,
)
from dve.protocol.logs import RateLimitedLog
from dve.protocol.pdus import EntityStatePdu, SignalPdu, TransferOwnershipPdu
from dve.protocol.session.auth import AuthRejected, RateLimit
from dve.protocol.session.receive import Anonymous, ControlReceiver, Rejected
from dve.protocol.session.sessions import Session, SessionLimitError
from dve.protocol.transport import Address
from dve.server.admission import Cookies, UsedCookies
from dve.server.app import Server
from dve.server.entities import EntityLimitError
from dve.sim.errors import SimError

#: Shared budgets of datagrams that carry no session, per second: Joins, and StatusRequests
#: apart from them so that `dve status` still answers while strangers flood Joins.
ANONYMOUS_PDUS_PER_S = 200.0
ANONYMOUS_BYTES_PER_S = 200_000.0
STATUS_PER_S = 50.0


class ControlHandler:
    """Handles one inbound control datagram at a time against a :class:`Server`."""

    def __init__(self, server: Server, log: RateLimitedLog, now: float) -> None:
        self.server = server
        self.log = log
        self.secret = server.settings.secret.encode() if server.settings.secret else None
        self.anonymous = RateLimit(ANONYMOUS_PDUS_PER_S, ANONYMOUS_BYTES_PER_S, now)
        self.status_limit = RateLimit(STATUS_PER_S, STATUS_PER_S * 64, now)
        self.cookies = Cookies()
        self.used_cookies = UsedCookies()
        self.receiver = ControlReceiver(server.sessions, self.secret, self._anonymous_limit)

    def reject(self, reason: str, address: Address, now: float, detail: str = "") -> None:
        self.server.metrics.reject(reason)
        self.log.warning(f"rejected_{reason}", now, source=f"{address[0]}:{address[1]}",
                         detail=detail[:200])

    def handle(self, data: bytes, address: Address, now: float) -> None:
        """One datagram; whatever happens inside, never raises."""
        try:
            self._handle(data, address, now)
        except Exception as exc:  # a bug met by hostile input: one counted reject, no crash
            self.reject(f"unexpected_{type(exc).__name__}", address, now, _describe(exc))

    def _handle(self, data: bytes, address: Address, now: float) -> None:
        self.server.metrics.received_bytes(len(data))
        if len(data) > self.server.settings.max_datagram:
            self.reject("oversize", address, now, f"{len(data)} bytes")
            return
        verdict = self.receiver.receive(data, address, now)
        if isinstance(verdict, Rejected):
            if verdict.error is not None:
                self.reject(f"malformed_{type(verdict.error).__name__}", address, now,
                            str(verdict.error))
            else:
                self.reject(verdict.reason, address, now)
            return
        if isinstance(verdict, Anonymous):
            try:
                self._anonymous(verdict.pdu, len(data), address, now)
            except AuthRejected as exc:
                self.reject(exc.reason, address, now)
            return
        session = verdict.session
        self.server.metrics.received("AuthTrailerPdu")
        for pdu in verdict.pdus:
            if self.server.sessions.get(session.token) is not session:
                break  # it left (or was ended) earlier in this datagram
            try:
                self._dispatch(session, pdu, address, now)
            except EntityLimitError as exc:  # the intent needed a new body: refused
                self.reject("no_entity_numbers", address, now, f"{type(pdu).__name__}: {exc}")
            except (SimError, EncodeError, ValueError) as exc:
                # input that decoded but cannot be applied (a pose the world refuses, ...)
                self.reject("unusable_input", address, now, f"{type(pdu).__name__}: {exc}")

    def _anonymous_limit(self, body: list[memoryview]) -> RateLimit:
        return self.status_limit if _is_status_request(body) else self.anonymous

    def _anonymous(self, pdu: AnyPdu, size: int, address: Address, now: float) -> None:
        self._count_in(pdu)
        if isinstance(pdu, JoinPdu):
            self._join(pdu, size, address, now)
        elif isinstance(pdu, StatusRequestPdu):
            self.server.mailbox.reply(address, self.server.status(pdu.nonce))
        else:
            raise AuthRejected("needs_session")

    def _join(self, pdu: JoinPdu, size: int, address: Address, now: float) -> None:
        """Challenge a Join without a valid cookie (no state kept); admit one with it."""
        server = self.server
        if not self.cookies.valid(pdu.cookie, address, pdu.nonce, now):
            if pdu.cookie:
                server.metrics.reject("bad_cookie")  # expired or forged: a fresh challenge
            challenge = JoinChallengePdu(nonce=pdu.nonce,
                                         cookie=self.cookies.issue(address, pdu.nonce, now))
            if len(challenge.encode()) > size:  # never send more than a stranger sent
                raise AuthRejected("short_join")
            server.mailbox.reply(address, challenge)
            return
        repeated = server.sessions.by_nonce(address, pdu.nonce) is not None
        if not repeated and not self.used_cookies.admissible(pdu.cookie, now):
            raise AuthRejected("cookie_reused")
        try:
            welcome = server.clients.join(pdu.nonce, pdu.client_name, address, pdu.wants_avatar,
                                  pdu.multicast, now, pdu.previous_token)
        except SessionLimitError:
            raise AuthRejected("server_full") from None
        except EntityLimitError:
            raise AuthRejected("no_entity_numbers") from None
        if not repeated:
            self.used_cookies.add(pdu.cookie, now)
            # one line per admitted session (Joins share the anonymous budget, so a flood
            # cannot flood the log); ascii() keeps a hostile name on one line
            self.log.log.info("client_joined", site=welcome.site, name=ascii(pdu.client_name),
                              source=f"{address[0]}:{address[1]}")
        server.mailbox.reply(address, welcome)

    def _count_in(self, pdu: AnyPdu) -> None:
        self.server.metrics.received(type(pdu).__name__)

    def _dispatch(self, session: Session, pdu: AnyPdu, address: Address, now: float) -> None:
        server = self.server
        self._count_in(pdu)
        if isinstance(pdu, HeartbeatPdu):
            server.mailbox.reply(address, *server.clients.heartbeat(session, pdu))
        elif isinstance(pdu, AvatarControlPdu):
            if not server.avatar_control(session, pdu.entity_id, pdu.velocity, pdu.yaw_rate):
                self.reject("not_owner", address, now, "AvatarControl for another entity")
        elif isinstance(pdu, TrackerStatePdu):
            if not server.tracker_state(session, pdu):
                self.reject("not_owner", address, now, "TrackerState for another entity")
        elif isinstance(pdu, HapticStatePdu):
            server.haptic_state(session, pdu)
        elif isinstance(pdu, EntityStatePdu):
            if not server.clients.owned_state(session, pdu):
                self.reject("spoofed_entity_state", address, now, str(pdu.entity_id))
        elif isinstance(pdu, TransferOwnershipPdu):
            server.mailbox.reply(address, server.clients.transfer(session, pdu))
        elif isinstance(pdu, NackPdu):
            server.clients.nack(session, pdu, now)  # answered to session.address, within budget
        elif isinstance(pdu, SignalPdu):
            if not server.clients.chat(session, pdu):
                self.reject("not_owner", address, now, "Signal from another entity")
        elif isinstance(pdu, LeavePdu):
            server.clients.leave(session, "leave", now)
        elif isinstance(pdu, StatusRequestPdu):
            server.mailbox.reply(address, server.status(pdu.nonce))
        elif isinstance(pdu, InterestPdu):
            # Clients pick their own groups from the group plan; a relayed client without
            # an avatar gets by unicast the groups it names here.
            session.interest_groups = frozenset(int(c) for c in pdu.cells)
        else:
            self.reject("unexpected_pdu", address, now, type(pdu).__name__)


def _describe(exc: Exception) -> str:
    """An exception's message for the log, even when formatting it fails too."""
    try:
        return str(exc)[:200]
    except Exception:  # e.g. a RecursionError again, from a deeply nested value
        return "(message unavailable)"


def _is_status_request(parts: list[memoryview]) -> bool:
    return len(parts) == 1 and parts[0][2] == StatusRequestPdu.PDU_TYPE and parts[0][3] == 150

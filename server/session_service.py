"""The server's sessions: Join → Welcome, leave and time-out, heartbeats, ownership, chat, Nack
answers, the late-join snapshot, and who needs the world relayed by unicast.

Apart from :class:`~dve.server.app.Server` (the world and the tick), so the tick reads the
relay lists and nothing else of them, and the session rules (the session table, the receive
verdicts, the Nack answer, the release rule) stay the session protocol's
(:mod:`dve.protocol.session`). Sans-I/O like the server: replies and events go to the
server's :class:`~dve.server.outbound.Mailbox`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from dve.protocol.codec import AnyPdu
from dve.protocol.enums import AcknowledgeFlag, AcknowledgeResponseFlag, TransferRole
from dve.protocol.extension import GonePdu, HeartbeatPdu, NackPdu, WelcomePdu
from dve.protocol.late_join_request import SnapshotRequestError, parse_snapshot_request
from dve.protocol.pdus import AcknowledgePdu, EntityStatePdu, SignalPdu, TransferOwnershipPdu
from dve.protocol.records import EntityId
from dve.protocol.session.auth import RateLimit, TokenBucket
from dve.protocol.session.sessions import Session, SessionLimitError, SessionTable
from dve.protocol.transport import Address
from dve.server.entities import EntityLimitError
from dve.server.late_join import late_join_frames
from dve.server.publishing import group_plan
from dve.server.reliability import SESSION_CHANNEL
from dve.server.world_input import check_within
from dve.sim.orientation import euler_to_quat

if TYPE_CHECKING:
    from dve.server.app import Server


class SessionService:
    """The session table and what sessions do to the server."""

    def __init__(self, server: Server) -> None:
        self.server = server
        self.table = SessionTable(server.table.thresholds.entity_timeout)
        #: Nack answers of all sessions together (each session has its own bucket too).
        self.recovery_budget = TokenBucket(server.settings.recovery_total_bytes_per_s, 0.0)
        self.relay_sessions: list[Session] = []  # relayed by their avatar's interest
        self.relay_bodies = np.zeros(0, np.int64)  # their avatars, in that order
        self.group_relays: list[Session] = []  # relayed by the groups they name (no avatar)

    def client_id(self, session: Session) -> EntityId:
        return EntityId(session.site, session.application, 0)

    # ------------------------------------------------------------------ join and leave
    def join(self, nonce: int, name: str, address: Address, wants_avatar: bool, multicast: bool,
             now: float, previous_token: bytes = b"") -> WelcomePdu:
        """Welcome a client; a repeated Join (its Welcome was lost) gets the same Welcome.

        ``previous_token`` names the session the client held before this rejoin: it ends
        now (if it was used from the same IP) instead of lingering until its time-out.
        Raises :class:`SessionLimitError` when the server is full of sessions that are not
        pending, :class:`EntityLimitError` when no entity number is free for the avatar.
        """
        existing = self.table.by_nonce(address, nonce)
        if existing is not None and existing.welcome is not None:
            return existing.welcome
        server = self.server
        if previous_token:
            self._end_previous(previous_token, address, now)
        if wants_avatar and not server.table.can_add():
            raise EntityLimitError("no DIS entity number is free for an avatar")
        self._make_room(now)
        s = server.settings
        session = self.table.create(nonce, name, address, multicast, now,
                                    RateLimit(s.rate_pdus, s.rate_bytes, now))
        avatar_entity = None
        if wants_avatar:
            session.avatar = server.spawn_avatar(session.site, name)
            avatar_entity = server.table.entity_id(session.avatar)
        if not multicast and session.avatar is not None:
            self.relay_sessions.append(session)
            self._update_relay()
        elif not multicast:
            self.group_relays.append(session)
        session.welcome = WelcomePdu(
            nonce=nonce, session_token=session.token, site=session.site,
            application=session.application, avatar=avatar_entity,
            group_plan=group_plan(server.interest), world_hash=server.world_hash,
            world_url=server.world_url, simulation_time=server.world.time,
            heartbeat_interval=s.heartbeat_interval, timeout=s.timeout,
            event_source=server.event_source, **self._group_key_fields(session.token),
        )
        server.count_entities()
        return session.welcome

    def _make_room(self, now: float) -> None:
        """Room for one more session: while the server is full or too many sessions are
        pending, the oldest pending one ends (a Join never followed up holds no slot)."""
        s = self.server.settings
        while len(self.table) >= s.max_clients or self.table.pending_count >= s.max_pending:
            oldest = self.table.oldest_pending()
            if oldest is None:
                raise SessionLimitError(f"{s.max_clients} clients already joined")
            self.leave(oldest, "pending_evicted", now)

    def _end_previous(self, token: bytes, address: Address, now: float) -> None:
        """End the session a rejoining client names, if it was used from the same IP."""
        old = self.table.get(token)
        if old is None:
            return
        if old.address[0] != address[0]:
            self.server.metrics.reject("previous_token_foreign")
            return
        self.leave(old, "rejoined", now)

    def leave(self, session: Session, reason: str, now: float) -> None:
        """Drop a session and everything it held: give back its objects, remove and announce
        its hands, its haptic tool and its avatar. A session already gone is left alone."""
        if self.table.get(session.token) is not session:
            return
        server = self.server
        self.table.drop(session, now)
        for body in sorted(session.owned):
            if server.ownership.release(body, session.site):
                self._announce_owner(body, server.server_id)
        session.owned.clear()
        if session in self.relay_sessions:
            self.relay_sessions.remove(session)
            self._update_relay()
        if session in self.group_relays:
            self.group_relays.remove(session)
        server.remove_bodies_of(session)
        server.metrics.totals[f"left_{reason}"] += 1

    def expire(self, now: float) -> list[Session]:
        """End silent sessions, and pending ones past ``pending_timeout``."""
        s = self.server.settings
        expired = self.table.expired(now, s.timeout, s.pending_timeout)
        for session in expired:
            self.leave(session, "pending_timeout" if session.pending else "timeout", now)
        return expired

    def _update_relay(self) -> None:
        self.relay_bodies = np.array([s.avatar for s in self.relay_sessions], np.int64)

    # ------------------------------------------------------------------ keeping in touch
    def heartbeat(self, session: Session, pdu: HeartbeatPdu) -> list[AnyPdu]:
        """The echo, and the group keys the client's heartbeat shows it lacks."""
        echo = HeartbeatPdu(session_token=session.token, sequence=pdu.sequence,
                            sent_time=pdu.sent_time)
        keys = self.server.group_keys
        if keys is None:
            return [echo]
        return [echo, *keys.updates(session.token, pdu.group_key_id)]

    def _group_key_fields(self, token: bytes) -> dict[str, object]:
        """The Welcome's group key, wrapped for the session ``token`` (none without a secret)."""
        keys = self.server.group_keys
        if keys is None:
            return {}
        key = keys.wrapped(token)
        return {"group_key_id": key.group_key_id, "group_key": key.group_key}

    def chat(self, session: Session, pdu: SignalPdu) -> bool:
        """Announce a client's Signal (text chat) as an event, if it speaks as its own avatar;
        stamped with the server's time like every event on the session group."""
        server = self.server
        if session.avatar is None or server.table.body_of(pdu.entity_id) != session.avatar:
            return False
        server.emit(pdu.replace(header=server.header()))
        return True

    # ------------------------------------------------------------------ ownership
    def owned_state(self, session: Session, pdu: EntityStatePdu) -> bool:
        """Apply an Entity State PDU for an object the client owns; False if it does not."""
        server = self.server
        body = server.table.body_of(pdu.entity_id)
        if body is None or body not in session.owned:
            return False
        check_within(pdu.location, "location")
        check_within(pdu.linear_velocity, "velocity")
        world = server.world
        row = world.row(body)
        world.position[row] = tuple(pdu.location)
        world.linear_velocity[row] = tuple(pdu.linear_velocity)
        world.orientation[row] = euler_to_quat(np.array(tuple(pdu.orientation)))
        world.wake(body)
        return True

    def transfer(self, session: Session, pdu: TransferOwnershipPdu) -> AcknowledgePdu:
        """Grant, refuse or take back ownership (the Mu3D lock)."""
        server = self.server
        body = server.table.body_of(pdu.transfer_entity_id)
        ok, why = False, "unknown_entity" if body is None else "bad_transfer_type"
        if (body is not None and pdu.transfer_type == TransferRole.REQUEST
                and body not in session.owned
                and len(session.owned) >= server.settings.max_owned_per_session):
            why = "owned_limit"  # a bound on what one session can lock away from everyone
        elif body is not None and pdu.transfer_type == TransferRole.REQUEST:
            grant = server.ownership.request(body, session.site)
            ok, why = grant.granted, grant.reason
            if ok and body not in session.owned:
                session.owned.add(body)
                self._announce_owner(body, self.client_id(session))
        elif body is not None and pdu.transfer_type == TransferRole.RELEASE:
            ok, why = server.ownership.release(body, session.site), "not_the_owner"
            if ok:
                session.owned.discard(body)
                self._announce_owner(body, server.server_id)
        if not ok:
            server.metrics.reject(f"ownership_{why}")
        return AcknowledgePdu(header=server.header(), originating_id=server.server_id,
                              receiving_id=self.client_id(session),
                              acknowledge_flag=AcknowledgeFlag.TRANSFER_OWNERSHIP,
                              response_flag=AcknowledgeResponseFlag.ABLE_TO_COMPLY if ok
                              else AcknowledgeResponseFlag.UNABLE_TO_COMPLY,
                              request_id=pdu.request_id)

    def _announce_owner(self, body: int, owner: EntityId) -> None:
        server = self.server
        server.emit(TransferOwnershipPdu(
            header=server.header(), originating_id=server.server_id, receiving_id=owner,
            request_id=server.next_request(), required_reliability_service=0,
            transfer_type=TransferRole.ANNOUNCE, transfer_entity_id=server.table.entity_id(body)))

    # ------------------------------------------------------------------ recovery
    def nack(self, session: Session, pdu: NackPdu, now: float) -> None:
        """Answer a Nack by unicast to the session's own address (never one a PDU names),
        within the session's recovery budget and the server's: what does not fit now
        waits for the client's next Nack, a gap too large for one burst gets Gone (the
        client re-syncs from the snapshot), so a Nack flood cannot amplify."""
        server = self.server
        m, mailbox = server.metrics, server.mailbox
        m.recovery_requests.inc()
        if pdu.channel != SESSION_CHANNEL:
            mailbox.reply(session.address, GonePdu(channel=pdu.channel, first_available=1))
            return
        s = server.settings
        if session.recovery is None:
            session.recovery = TokenBucket(s.recovery_bytes_per_s, now)
        budget = min(session.recovery.available(now), self.recovery_budget.available(now))
        answer = server.events.answer(pdu.ranges, budget, s.recovery_bytes_per_s)
        sent = sum(map(len, answer.datagrams))
        session.recovery.take(sent, now)
        self.recovery_budget.take(sent, now)
        m.recovery_resent.inc(len(answer.datagrams))
        m.recovery_bytes.inc(sent)
        m.recovery_deferred.inc(answer.deferred)
        if answer.datagrams:
            mailbox.resend(session.address, answer.datagrams)
        if answer.refused:
            m.recovery_refused.inc()
        if answer.gone is not None:
            m.recovery_gone.inc()
            mailbox.reply(session.address, answer.gone)

    def late_join(self, request: bytes) -> list[bytes] | None:
        """The snapshot frames for a live session's request; None for an unknown token.
        With a secret the request must be signed with a fresh counter, so neither the
        Welcome's token alone nor a captured request fetches the world."""
        server = self.server
        secret = server.settings.secret.encode() if server.settings.secret else None
        asked = parse_snapshot_request(request, secret)
        session = self.table.get(asked.token)
        if session is None:
            return None
        if secret is not None:
            if asked.counter <= session.snapshot_counter:
                raise SnapshotRequestError("snapshot_replay")
            session.snapshot_counter = asked.counter
        self.table.promote(session)  # a follow-up to its Welcome, like a datagram
        server.metrics.snapshot_requests.inc()
        return late_join_frames(server.table, server.world_hash,
                                {SESSION_CHANNEL: server.events.last_sequence})

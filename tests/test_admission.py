"""Admission and session hygiene (issue #24, items 2, 4, 6, 7, 9 and 14): return-routability
cookies, pending sessions, replayed Joins, the signed snapshot request, rejoins, recycled
entity numbers and site ids, PDUs after a Leave, sessions that move, and the control
handler's last line of defence.

The in-process tests drive the sans-I/O :class:`Server` through the real
:class:`ControlHandler` with the real client :class:`Session` building the datagrams, on a
clock the test moves; the ``netns`` tests attack a real `dve server` process.
"""

from __future__ import annotations

import asyncio
import logging
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.cli_server import server_command
from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.session import Session as ClientSession
from dve.client.session import join_bytes
from dve.protocol.bundle import unbundle
from dve.protocol.codec import AnyPdu, decode, decode_datagram
from dve.protocol.enums import TransferRole
from dve.protocol.extension import (
    HapticStatePdu,
    JoinChallengePdu,
    JoinPdu,
    LeavePdu,
    StatusReportPdu,
    StatusRequestPdu,
    WelcomePdu,
)
from dve.protocol.late_join_request import (
    SnapshotRequestError,
    parse_snapshot_request,
    snapshot_request,
)
from dve.protocol.logs import EventLog, RateLimitedLog
from dve.protocol.pdus import (
    AcknowledgePdu,
    CreateEntityPdu,
    RemoveEntityPdu,
    TransferOwnershipPdu,
)
from dve.protocol.records import EntityId
from dve.protocol.session import sessions
from dve.protocol.session.auth import sign
from dve.protocol.session.id_pool import IdPool
from dve.protocol.transport import UdpEndpoint
from dve.server import entities
from dve.server.admission import COOKIE_LIFETIME_S, COOKIE_SIZE, Cookies, UsedCookies
from dve.server.app import Server, load_server_world
from dve.server.config import ConfigError, ServerSettings, load_settings
from dve.server.control import ControlHandler

from test_server_support import CONTROL, TestClient, late_join_snapshot, run_server

SECRET = b"correct horse battery"
HOME = ("127.0.0.1", 40000)
#: Seconds between two Joins of a test: well inside the anonymous budget (200/s).
STEP = 0.02
_WORLD = load_server_world(None)


# --------------------------------------------------------------------------- harness
class Harness:
    """An in-process server and its control handler; ``send`` returns the replies."""

    def __init__(self, secret: bytes | None = None, **changes: object) -> None:
        loaded, world_hash = load_server_world(None)
        self.secret = secret
        self.server = Server(ServerSettings(secret=secret.decode() if secret else None,
                                            **changes), loaded, world_hash)
        log = RateLimitedLog(EventLog(logging.getLogger("dve.test_admission")))
        self.handler = ControlHandler(self.server, log, 0.0)
        self.events: list[AnyPdu] = []

    def send(self, data: bytes, address: tuple[str, int], now: float) -> list[AnyPdu]:
        self.handler.handle(data, address, now)
        return self.take(address)

    def take(self, address: tuple[str, int]) -> list[AnyPdu]:
        """Replies to ``address`` queued so far (events are kept in :attr:`events`)."""
        outbox = self.server.take_pending()
        self.events += [decode_datagram(e)[0] for e in outbox.events]  # event, then its tag
        return [p for to, datagrams in outbox.unicast if to == address
                for d in datagrams for p in decode_datagram(d)]

    def client(self, name: str = "c", avatar: bool = True) -> ClientSession:
        return ClientSession(name, avatar, True, self.secret)

    def join(self, client: ClientSession, address: tuple[str, int], now: float
             ) -> WelcomePdu:
        """The two round trips of a real client: Join, challenge, Join with the cookie."""
        (challenge,) = self.send(client.join_datagram(), address, now)
        assert isinstance(challenge, JoinChallengePdu)
        answer = client.answer_challenge(challenge)
        assert answer is not None
        (welcome,) = self.send(answer, address, now)
        assert isinstance(welcome, WelcomePdu) and client.accept_welcome(welcome, now)
        return welcome

    def rejected(self, reason: str) -> float:
        return self.server.metrics.registry.get_sample_value(
            "dve_rejects_total", {"reason": reason}) or 0.0


# --------------------------------------------------------------------------- pure parts
@settings(max_examples=60, deadline=None)
@given(ip=st.ip_addresses(v=4).map(str), port=st.integers(0, 65535),
       nonce=st.integers(0, 2**63 - 1), issued=st.floats(0, 1e7),
       age=st.floats(0, 30), other_port=st.integers(0, 65535))
def test_a_cookie_binds_its_address_nonce_and_lifetime(ip, port, nonce, issued, age,
                                                       other_port) -> None:
    cookies = Cookies()
    cookie = cookies.issue((ip, port), nonce, issued)
    assert len(cookie) == COOKIE_SIZE
    fresh = int(issued + age) - int(issued) <= COOKIE_LIFETIME_S
    assert cookies.valid(cookie, (ip, port), nonce, issued + age) == fresh
    if other_port != port:
        assert not cookies.valid(cookie, (ip, other_port), nonce, issued)
    assert not cookies.valid(cookie, (ip, port), nonce + 1, issued)
    assert not Cookies().valid(cookie, (ip, port), nonce, issued)  # another process's key
    forged = cookie[:-1] + bytes([cookie[-1] ^ 1])
    assert not cookies.valid(forged, (ip, port), nonce, issued)
    assert not cookies.valid(b"", (ip, port), nonce, issued)


def test_used_cookies_expire_and_stay_bounded() -> None:
    used = UsedCookies(limit=3)
    for i in range(3):
        assert used.admissible(bytes([i]), 0.0)
        used.add(bytes([i]), 0.0)
    assert not used.admissible(b"\x00", 1.0)  # used already
    assert not used.admissible(b"\x09", 1.0) and len(used) == 3  # full: refuse, not forget
    assert used.admissible(b"\x00", COOKIE_LIFETIME_S + 1.5) and len(used) == 0  # expired


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.floats(0, 5)), max_size=120))
def test_id_pool_never_hands_out_an_id_in_use_or_resting(ops) -> None:
    pool = IdPool(10, 19, quarantine=12.0)
    now, held, rested = 0.0, set(), {}
    for take, dt in ops:
        now += dt
        if take or not held:
            got = pool.take(now)
            if got is None:  # only when every id is held or still resting
                assert len(held) + sum(now - t < 12.0 for t in rested.values()) == 10
                continue
            assert 10 <= got <= 19 and got not in held
            assert now - rested.pop(got, -1e9) >= 12.0
            held.add(got)
        else:
            back = min(held)
            held.discard(back)
            pool.give_back(back, now)
            rested[back] = now


def test_snapshot_request_rule() -> None:
    token = b"t" * 16
    assert parse_snapshot_request(token, None).token == token
    signed = snapshot_request(token, 7, SECRET)
    assert parse_snapshot_request(signed, SECRET).counter == 7
    for bad, reason in ((token, "snapshot_unsigned"),
                        (snapshot_request(token, 7, b"another secret"), "snapshot_bad_mac"),
                        (signed[:-1] + b"\x00", "snapshot_bad_mac")):
        with pytest.raises(SnapshotRequestError) as refused:
            parse_snapshot_request(bad, SECRET)
        assert refused.value.reason == reason


def test_pending_settings_come_from_file_env_and_flags(tmp_path) -> None:
    toml = tmp_path / "dve.toml"
    toml.write_text("pending_timeout = 2\nmax_pending = 32\n")
    settings = load_settings(toml, {"DVE_MAX_PENDING": "64"}, {"pending_timeout": 1.5})
    assert (settings.pending_timeout, settings.max_pending) == (1.5, 64)
    assert ServerSettings().pending_timeout == 3.0 and ServerSettings().max_pending == 256
    with pytest.raises(ConfigError, match="DVE_PENDING_TIMEOUT"):
        load_settings(None, {"DVE_PENDING_TIMEOUT": "soon"})
    with pytest.raises(ConfigError, match="max_pending"):
        ServerSettings(max_pending=0)
    flags = {p.name for p in server_command.params}
    assert {"pending_timeout", "max_pending"} <= flags


# --------------------------------------------------------------------------- admission
def test_one_shot_joins_get_a_challenge_and_make_no_session() -> None:
    """Spoofed Joins never see their challenge: they cost the server no session, no slot."""
    h = Harness()
    for i in range(500):
        join = JoinPdu(client_name="spoof", nonce=i).encode()
        (reply,) = h.send(join, (f"10.0.{i // 250}.{i % 250}", 1000 + i), i * STEP)
        assert isinstance(reply, JoinChallengePdu) and reply.nonce == i
        assert len(reply.encode()) <= len(join)  # the answer never amplifies
    assert len(h.server.sessions) == 0 and h.server.world.count == _WORLD[0].world.count
    short = JoinPdu(client_name="", nonce=1).encode()[:12]  # a header that lies
    assert h.send(short, HOME, 11.0) == []


def test_a_cookie_works_only_from_its_address_within_its_lifetime() -> None:
    h = Harness()
    client = h.client()
    (challenge,) = h.send(client.join_datagram(), HOME, 0.0)
    answer = client.answer_challenge(challenge)
    for elsewhere in (("127.0.0.1", 40001), ("127.0.0.2", 40000)):
        assert [type(p) for p in h.send(answer, elsewhere, 0.5)] == [JoinChallengePdu]
    (stale,) = h.send(answer, HOME, COOKIE_LIFETIME_S + 1.0)  # expired: a fresh challenge
    assert isinstance(stale, JoinChallengePdu) and stale.cookie != challenge.cookie
    assert len(h.server.sessions) == 0 and h.rejected("bad_cookie") == 3
    welcome = h.send(client.answer_challenge(stale), HOME, COOKIE_LIFETIME_S + 1.5)[0]
    assert isinstance(welcome, WelcomePdu) and len(h.server.sessions) == 1
    # the Welcome was lost: the same Join again gets the same Welcome, not a second session
    assert h.send(client.answer_challenge(stale), HOME, COOKIE_LIFETIME_S + 2.0) == [welcome]
    assert len(h.server.sessions) == 1


def test_a_captured_signed_join_is_useless_elsewhere_later_or_twice() -> None:
    h = Harness(SECRET)
    client = h.client()
    first = client.join_datagram()
    (challenge,) = h.send(first, HOME, 0.0)
    captured = client.answer_challenge(challenge)
    welcome = h.send(captured, HOME, 0.1)[0]
    assert isinstance(welcome, WelcomePdu)
    for port in range(300):  # the attacker replays it from 300 other ports
        h.send(captured, ("127.0.0.1", 50000 + port), 0.2 + port * STEP)
    assert len(h.server.sessions) == 1
    # the session ends; replaying the Join from its own address makes no new one
    client.accept_welcome(welcome, 0.1)
    h.send(client.leave_datagram(), HOME, 7.0)
    assert len(h.server.sessions) == 0
    assert h.send(captured, HOME, 7.5) == [] and h.rejected("cookie_reused") == 1
    assert isinstance(h.send(captured, HOME, 12.0)[0], JoinChallengePdu)  # expired
    # the cookieless Join replayed from elsewhere earns a cookie for there, but the mac
    # covers the cookie: the captured trailer does not sign a Join that carries it
    elsewhere = ("127.0.0.9", 40000)
    (theirs,) = h.send(first, elsewhere, 13.0)
    trailer = bytes(unbundle(first)[-1])
    body = JoinPdu(client_name="c", nonce=client.nonce, wants_avatar=True, multicast=True,
                   cookie=theirs.cookie).encode()
    assert h.send(body + trailer, elsewhere, 13.1) == [] and h.rejected("bad_mac") == 1
    assert len(h.server.sessions) == 0


def test_the_welcome_token_alone_cannot_fetch_the_snapshot_with_a_secret() -> None:
    h = Harness(SECRET)
    client = h.client()
    welcome = h.join(client, HOME, 0.0)
    with pytest.raises(SnapshotRequestError, match="snapshot_unsigned"):
        h.server.clients.late_join(welcome.session_token)
    request = client.snapshot_request()
    assert h.server.clients.late_join(request)[-1] == b"\x00\x00\x00\x00"  # served, empty end frame
    with pytest.raises(SnapshotRequestError, match="snapshot_replay"):
        h.server.clients.late_join(request)
    assert h.server.clients.late_join(client.snapshot_request()) is not None  # a fresh counter
    assert h.server.clients.late_join(snapshot_request(b"x" * 16, 1, SECRET)) is None  # unknown


def test_pending_sessions_time_out_and_the_oldest_makes_room() -> None:
    h = Harness(max_pending=3, pending_timeout=3.0)
    clients = [h.client(f"p{i}", avatar=False) for i in range(5)]
    for i, client in enumerate(clients):
        h.join(client, ("127.0.0.1", 41000 + i), i * 0.1)
    assert len(h.server.sessions) == 3  # the two oldest pending ones made room
    assert h.server.sessions.get(clients[0].token) is None
    h.send(clients[4].heartbeat_datagram(0.5), ("127.0.0.1", 41004), 0.5)  # promoted
    assert [s.name for s in h.server.clients.expire(3.45)] == ["p2", "p3"]
    assert [s.name for s in h.server.sessions] == ["p4"]
    assert h.server.clients.expire(12.0) == [] and len(h.server.sessions) == 1


def test_squatting_pending_sessions_does_not_lock_out_real_clients() -> None:
    """80 Joins/s that answer the challenge but never heartbeat, against a server of 64
    slots: every real client still joins and keeps its session."""
    h = Harness(max_clients=64)
    real: list[ClientSession] = []
    now = 0.0
    for i in range(800):  # 10 s of squatting
        now = i / 80
        h.join(h.client(f"squat{i}", avatar=False), ("127.0.0.1", 20000 + i), now)
        if i % 40 == 20:  # a real client every half second: its first heartbeat follows
            real.append(h.client(f"real{len(real)}"))  # the Welcome, then one a second
            address = ("127.0.0.2", 30000 + len(real))
            h.join(real[-1], address, now)
            h.send(real[-1].heartbeat_datagram(now), address, now)
        if i % 80 == 0:
            for n, client in enumerate(real):
                h.send(client.heartbeat_datagram(now), ("127.0.0.2", 30001 + n), now)
            h.server.clients.expire(now)
    assert len(real) == 20
    assert all(h.server.sessions.get(c.token) is not None for c in real)
    assert h.server.sessions.pending_count <= 64 - 20
    assert h.rejected("server_full") == 0


def test_a_rejoin_naming_the_previous_token_ends_the_old_session_at_once() -> None:
    h = Harness()
    client = h.client()
    old = h.join(client, HOME, 0.0)
    h.send(client.heartbeat_datagram(0.1), HOME, 0.1)
    client.forget()  # e.g. a (forged) Stop/Freeze: the client rejoins
    new = h.join(client, ("127.0.0.1", 40007), 1.0)
    assert [s.token for s in h.server.sessions] == [new.session_token]
    removed = [p.receiving_id for p in h.events if isinstance(p, RemoveEntityPdu)]
    assert removed == [old.avatar]
    assert h.server.metrics.totals["left_rejoined"] == 1
    # a token named from another IP ends nothing (the token travelled to someone else)
    stranger = h.client("s")
    stranger.previous_token = new.session_token
    h.join(stranger, ("10.1.1.1", 40000), 2.0)
    assert len(h.server.sessions) == 2 and h.rejected("previous_token_foreign") == 1


def test_a_session_whose_address_changes_leaves_nothing_behind() -> None:
    h = Harness()
    for i in range(50):
        client = h.client(f"m{i}", avatar=False)
        first = ("127.0.0.1", 42000 + i)
        h.join(client, first, i * 0.1)
        moved = ("127.0.0.1", 43000 + i)  # a NAT rebinding: the same session, a new port
        h.send(client.heartbeat_datagram(i * 0.1), moved, i * 0.1)
        assert h.server.sessions.get(client.token).address == moved
        h.send(client.leave_datagram(), moved, i * 0.1)
        assert h.server.sessions.by_nonce(first, client.nonce) is None
    assert len(h.server.sessions) == 0 and h.server.sessions.pending_count == 0


# --------------------------------------------------------------------------- leave
def test_nothing_is_dispatched_after_leave_and_leave_releases_everything() -> None:
    h = Harness()
    client = h.client()
    welcome = h.join(client, HOME, 0.0)
    crate = h.server.table.entity_id(h.server.world.names["crate-haptic"])
    me = EntityId(welcome.site, welcome.application, 0)
    request = TransferOwnershipPdu(originating_id=me, receiving_id=me,
                                   transfer_type=TransferRole.REQUEST,
                                   transfer_entity_id=crate).encode()
    leave = LeavePdu(session_token=welcome.session_token).encode()
    replies = h.send(client.seal([request, leave, request]), HOME, 0.1)
    assert [type(p) for p in replies] == [AcknowledgePdu]
    row = h.server.world.row(h.server.world.names["crate-haptic"])
    assert h.server.world.owner[row] == -1  # given back at the Leave, not locked for good

    client = h.client()
    welcome = h.join(client, HOME, 1.0)
    tool = HapticStatePdu(entity_id=welcome.avatar, tool_position=(2.0, -6.0, 1.0),
                          tool_orientation=(0.0, 0.0, 0.0, 1.0),
                          tool_velocity=(0.0, 0.0, 0.0), commanded_force=(0.0, 0.0, 0.0),
                          timestamp=0.0).encode()
    leave = LeavePdu(session_token=welcome.session_token).encode()
    h.send(client.seal([tool, leave, tool]), HOME, 1.1)
    assert not h.server.haptics.tools and len(h.server.avatars) == 0
    assert h.server.world.count == _WORLD[0].world.count  # no orphan body of any kind
    created = sum(isinstance(p, CreateEntityPdu) for p in h.events)
    assert created == sum(isinstance(p, RemoveEntityPdu) for p in h.events) == 3


# --------------------------------------------------------------------------- ids
def _haptic_cycle(h: Harness, client: ClientSession, address: tuple[str, int], now: float
                  ) -> None:
    """Join, then one datagram [HapticState, Leave]: a tool body made and removed."""
    welcome = h.join(client, address, now)
    tool = HapticStatePdu(entity_id=EntityId(welcome.site, welcome.application, 0),
                          tool_position=(2.0, -6.0, 1.0), tool_orientation=(0.0, 0.0, 0.0, 1.0),
                          tool_velocity=(0.0, 0.0, 0.0), commanded_force=(0.0, 0.0, 0.0),
                          timestamp=0.0)
    h.send(client.seal([tool.encode(), LeavePdu(session_token=welcome.session_token).encode()]),
           address, now)


def test_entity_numbers_are_recycled_after_the_dis_timeout_and_exhaustion_refuses(
        monkeypatch) -> None:
    """[HapticState, Leave] churn: with 10 numbers beyond the world file's, numbers come
    back after 12 s of simulated time, a body that finds none is refused (counted), and
    the server never raises."""
    first = _WORLD[0].world.count + 1
    monkeypatch.setattr(entities, "MAX_ENTITY_NUMBER", first + 9)
    h = Harness()
    removed_at: dict[int, float] = {}
    reused = 0
    for i in range(200):
        h.server.world.time = now = i * 0.25
        _haptic_cycle(h, h.client(f"h{i}", avatar=False), ("127.0.0.1", 44000 + i), now)
        for pdu in h.events:
            number = pdu.receiving_id.entity
            if isinstance(pdu, CreateEntityPdu):
                assert first <= number <= first + 9
                if number in removed_at:
                    assert now - removed_at.pop(number) >= 12.0  # the DIS time-out
                    reused += 1
            elif isinstance(pdu, RemoveEntityPdu):
                removed_at[number] = now
        h.events.clear()
    assert reused > 10 and h.rejected("no_entity_numbers") > 0
    assert h.server.world.count == _WORLD[0].world.count
    assert h.rejected("unexpected_EntityLimitError") == 0


def test_a_join_for_an_avatar_without_a_free_number_is_refused(monkeypatch) -> None:
    monkeypatch.setattr(entities, "MAX_ENTITY_NUMBER", _WORLD[0].world.count + 1)
    h = Harness()
    h.join(h.client("a"), HOME, 0.0)
    client = h.client("b")
    (challenge,) = h.send(client.join_datagram(), ("127.0.0.1", 2), 0.1)
    assert h.send(client.answer_challenge(challenge), ("127.0.0.1", 2), 0.1) == []
    assert h.rejected("no_entity_numbers") == 1 and len(h.server.sessions) == 1
    h.join(h.client("observer", avatar=False), ("127.0.0.1", 3), 0.2)  # needs no number
    assert len(h.server.sessions) == 2


def test_site_ids_are_recycled_after_the_dis_timeout_and_exhaustion_is_server_full(
        monkeypatch) -> None:
    monkeypatch.setattr(sessions, "LAST_CLIENT_SITE", sessions.FIRST_CLIENT_SITE + 2)
    h = Harness()
    sites = []
    for i in range(3):
        sites.append(h.join(h.client(f"s{i}", avatar=False), ("127.0.0.1", 45000 + i),
                            i * STEP).site)
    for session in list(h.server.sessions):
        h.server.clients.leave(session, "leave", 1.0)
    client = h.client("late", avatar=False)
    (challenge,) = h.send(client.join_datagram(), HOME, 5.0)
    assert h.send(client.answer_challenge(challenge), HOME, 5.0) == []  # all resting
    assert h.rejected("server_full") == 1
    assert h.join(h.client("later", avatar=False), HOME, 13.5).site == sites[0]


# --------------------------------------------------------------------------- defence
def test_an_unexpected_exception_is_one_counted_reject_not_a_crash(monkeypatch) -> None:
    h = Harness()

    def broken(nonce: int) -> StatusReportPdu:
        raise KeyError("a bug the fuzzer found")

    monkeypatch.setattr(h.server, "status", broken)
    for i in range(3):
        assert h.send(StatusRequestPdu(nonce=i).encode(), HOME, i * STEP) == []
    assert h.rejected("unexpected_KeyError") == 3
    h.join(h.client(), HOME, 1.0)  # the handler goes on serving


# --------------------------------------------------------------------------- real server
async def _status(client: TestClient) -> dict[str, float]:
    request = StatusRequestPdu(nonce=7).encode()
    await client.send_raw(sign(request, b"", 0, client.secret) if client.secret else request)
    return (await client.reply(StatusReportPdu)).stats


async def _squat(rate: float, seconds: float, answer: bool) -> int:
    """Joins from fresh ports at ``rate``/s; with ``answer`` they echo the cookie (and
    never heartbeat). Returns how many were sent."""
    sockets = [await UdpEndpoint.open(0) for _ in range(16)]
    sent = 0
    try:
        started = time.monotonic()
        while time.monotonic() - started < seconds:
            endpoint = sockets[sent % len(sockets)]
            join = JoinPdu(client_name="squat", nonce=sent, wants_avatar=False)
            await endpoint.send([join.encode()], CONTROL)
            if answer:
                try:
                    data, _ = await asyncio.wait_for(endpoint.recv(), 0.2)
                    challenge = decode(unbundle(data)[0])
                    if isinstance(challenge, JoinChallengePdu):
                        await endpoint.send([join.replace(cookie=challenge.cookie).encode()],
                                            CONTROL)
                except TimeoutError:
                    pass
            sent += 1
            await asyncio.sleep(max(0.0, started + sent / rate - time.monotonic()))
    finally:
        for endpoint in sockets:
            await endpoint.aclose()
    return sent


@pytest.mark.netns
async def test_real_server_one_shot_joins_and_squatters_lock_nobody_out(netns) -> None:
    with run_server(netns, "--tick-hz", "30", env={"DVE_MAX_CLIENTS": "24"}):
        async with TestClient.connect("watch", multicast=False) as watch:
            assert await _squat(150, 1.0, answer=False) > 100  # one-shot: no echo
            assert (await _status(watch))["clients"] == 0
            squat = asyncio.create_task(_squat(80, 4.0, answer=True))
            joined = 0
            for i in range(8):
                await asyncio.sleep(0.3)
                async with TestClient.connect(f"real{i}", multicast=False) as real:
                    await real.join(wants_avatar=False, timeout=3.0)
                    await real.heartbeat()
                    joined += 1
            assert await squat > 250
            assert joined == 8
            await asyncio.sleep(4.5)  # the squatters' pending sessions time out; the
            assert (await _status(watch))["clients"] == 8  # real ones stay (no Leave sent)


@pytest.mark.netns
async def test_real_server_replayed_signed_join_and_unsigned_snapshot_get_nothing(
        netns) -> None:
    with run_server(netns, "--tick-hz", "30", "--secret", SECRET.decode()):
        async with TestClient.connect("victim", secret=SECRET, multicast=False) as victim:
            await victim.send_raw(join_bytes(JoinPdu(client_name="victim", nonce=5), SECRET))
            challenge = await victim.reply(JoinChallengePdu)
            captured = join_bytes(JoinPdu(client_name="victim", nonce=5,
                                          cookie=challenge.cookie), SECRET)
            await victim.send_raw(captured)
            victim.welcome = await victim.reply(WelcomePdu)
            attackers = [await UdpEndpoint.open(0) for _ in range(300)]
            try:
                for attacker in attackers:
                    await attacker.send([captured], CONTROL)
                    await asyncio.sleep(0.004)
            finally:
                for attacker in attackers:
                    await attacker.aclose()
            await asyncio.sleep(0.3)
            assert (await _status(victim))["clients"] == 1
            token = victim.welcome.session_token
            with pytest.raises((asyncio.IncompleteReadError, ConnectionError)):
                await late_join_snapshot(token)  # the Welcome's token alone
            signed = snapshot_request(token, 1, SECRET)
            header, states = await late_join_snapshot(signed)
            assert header["entities"] == len(states) > 0
            with pytest.raises((asyncio.IncompleteReadError, ConnectionError)):
                await late_join_snapshot(signed)  # the same request replayed


@pytest.mark.netns
async def test_real_client_rejoin_ends_its_old_session_at_once(netns) -> None:
    with run_server(netns, "--tick-hz", "30"):
        async with TestClient.connect("watch", multicast=False) as watch:
            config = ClientConfig(name="rejoiner", wants_avatar=True, multicast="off",
                                  join_timeout=5.0)
            async with Client(config) as client:
                old = client.welcome
                client._server_stopped("a forged Stop/Freeze")  # what the client does then
                await watch.wait_for(lambda: client.welcome not in (None, old), 5.0,
                                     "the rejoin")
                assert (await _status(watch))["clients"] == 1  # no zombie for 12 s

"""Unit tests of the server's pure parts: settings, overrun policy, event channel, auth,
and whole ticks of an in-process server (disk snapshots: test_snapshots_restore.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from dve.client.status import format_status
from dve.protocol.batch import decode_entity_states
from dve.protocol.bundle import unbundle
from dve.protocol.codec import decode, decode_datagram
from dve.protocol.extension import (
    EventSequencePdu,
    ForceFeedbackPdu,
    HapticStatePdu,
    TrackerSensor,
    TrackerStatePdu,
)
from dve.protocol.pdus import CollisionPdu, CreateEntityPdu, RemoveEntityPdu, SignalPdu
from dve.protocol.records import EntityId
from dve.protocol.session.auth import AuthRejected, RateLimit, TokenBucket, sign, trailer_of, verify
from dve.protocol.session.sessions import SessionLimitError
from dve.server.app import Server, load_server_world
from dve.server.config import ConfigError, ServerSettings, load_settings, reloaded
from dve.server.pipeline import STAGES, run_tick
from dve.server.reliability import EventChannel
from dve.server.tick import plan
from dve.server.world_input import OutOfWorld

# --------------------------------------------------------------------------- settings


def test_layers_flags_over_env_over_file_over_defaults(tmp_path) -> None:
    path = tmp_path / "dve.toml"
    path.write_text('[server]\ntick_hz = 30\nport = 4000\ncontrol_port = 4001\n')
    s = load_settings(path, {"DVE_PORT": "5000", "DVE_TIMEOUT": "20"}, {"port": 6000})
    assert (s.tick_hz, s.port, s.timeout, s.control_port, s.snapshot_port) == (
        30.0, 6000, 20.0, 4001, 3002)


@pytest.mark.parametrize(("env", "flags", "named"), [
    ({"DVE_TICK_HZ": "fast"}, {}, "DVE_TICK_HZ"),
    ({"DVE_NOPE": "1"}, {}, "DVE_NOPE"),
    ({}, {"tick_hz": 0.0}, "tick_hz"),
    ({}, {"group_base": "224.0.0.1"}, "group_base"),
    ({}, {"grid_pool": "239.255.0.0/24"}, "grid_pool"),  # holds the session group
    ({}, {"timeout": 0.5}, "timeout"),
    ({}, {"restore": True}, "restore"),
    ({}, {"secret": "short"}, "secret"),
])
def test_bad_settings_name_their_source(env, flags, named) -> None:
    with pytest.raises(ConfigError, match=named):
        load_settings(None, env, flags)


def test_unknown_key_in_file_is_refused(tmp_path) -> None:
    path = tmp_path / "dve.toml"
    path.write_text("tick_hzz = 3\n")
    with pytest.raises(ConfigError, match="tick_hzz"):
        load_settings(path, {}, {})


def test_reload_changes_only_reloadable_settings() -> None:
    now = ServerSettings()
    fresh = dataclasses.replace(now, rate_pdus=5.0, port=9999, log_level="debug")
    merged, changed = reloaded(now, fresh)
    assert (merged.rate_pdus, merged.port, merged.log_level) == (5.0, 3000, "debug")
    assert changed == ["log_level", "rate_pdus"]


# --------------------------------------------------------------------------- overruns


def test_on_time_tick_runs_one_step() -> None:
    s = plan(now=1.0, deadline=1.0, period=0.1)
    assert (s.steps, s.dropped) == (1, 0) and s.next_deadline == pytest.approx(1.1)


def test_late_tick_catches_up_physics_without_publishing_twice() -> None:
    s = plan(now=1.25, deadline=1.0, period=0.1)
    assert (s.steps, s.dropped) == (3, 0) and s.next_deadline == pytest.approx(1.3)


@given(st.floats(0.0, 100.0), st.floats(1e-3, 0.1))
def test_far_behind_lets_time_go_instead_of_spiralling(lag, period) -> None:
    s = plan(now=10.0 + lag, deadline=10.0, period=period, max_catchup=4)
    assert 1 <= s.steps <= 5
    assert s.next_deadline > 10.0 + lag - period  # never a backlog beyond one tick
    assert s.steps - 1 + s.dropped == int(((10.0 + lag) - 10.0) // period)


# --------------------------------------------------------------------------- events


def test_channel_sequences_resends_and_gone() -> None:
    channel = EventChannel(0, window=4, exercise=3)
    sent = [channel.emit(RemoveEntityPdu(request_id=i)) for i in range(6)]
    event, head = (decode(p) for p in unbundle(sent[5]))  # the standard PDU first
    assert isinstance(head, EventSequencePdu) and head.sequence == 6
    assert head.header.exercise_id == 3 and event.request_id == 5
    answer = channel.answer(((4, 5),))
    assert answer.datagrams == sent[3:5] and answer.gone is None
    old = channel.answer(((1, 6),))  # the receiver re-syncs: nothing is resent with Gone
    assert old.datagrams == [] and old.gone.first_available == 3
    assert channel.answer(((7, 9),)).datagrams == []  # nothing from the future


# --------------------------------------------------------------------------- auth


def test_trailer_mac_counter_and_forgery() -> None:
    token = b"k" * 16
    datagram = sign(b"body-bytes", token, 5, b"secret-secret")
    part = unbundle(datagram[len(b"body-bytes"):])[0]
    trailer = trailer_of(part)
    body = memoryview(datagram)[:len(b"body-bytes")]
    verify(trailer, body, 4, b"secret-secret")
    with pytest.raises(AuthRejected, match="replay"):
        verify(trailer, body, 5, b"secret-secret")
    with pytest.raises(AuthRejected, match="bad_mac"):
        verify(trailer, body, 4, b"another-secret")
    with pytest.raises(AuthRejected, match="bad_mac"):
        verify(trailer, memoryview(b"body-bytez"), 4, b"secret-secret")


def test_token_bucket_allows_its_rate() -> None:
    bucket = TokenBucket(10.0, now=0.0)
    assert sum(bucket.take(1, 0.0) for _ in range(20)) == 10
    assert sum(bucket.take(1, 0.5) for _ in range(20)) == 5
    limit = RateLimit(100.0, 1000.0, 0.0)
    assert limit.allow(1, 900, 0.0) and not limit.allow(1, 200, 0.0)


# --------------------------------------------------------------------------- server ticks


@pytest.fixture(scope="module")
def world_source():
    return load_server_world(None)


def _server(world_source, **changes) -> Server:
    _, world_hash = world_source
    loaded, _ = load_server_world(None)
    return Server(ServerSettings(**changes), loaded, world_hash)


def _published(outbox) -> np.ndarray:
    ids = [decode_entity_states(d).entity_id[:, 2] for _, ds, _ in outbox.multicast for d in ds]
    return np.concatenate(ids) if ids else np.zeros(0)


def test_first_tick_publishes_every_entity_once_then_dead_reckoning_thins_it(world_source
                                                                           ) -> None:
    server = _server(world_source)
    first = run_tick(server)
    ids = _published(first)
    assert sorted(ids.tolist()) == sorted((server.world.id + 1).tolist())
    counts = [len(_published(run_tick(server))) for _ in range(30)]
    assert max(counts[10:]) < len(ids) / 2  # resting bodies stay silent until a heartbeat
    assert all(len(d) <= 1400 for _, ds, _ in first.multicast for d in ds)


def test_join_leave_announce_and_keep_rows_aligned(world_source) -> None:
    server = _server(world_source)
    a = server.clients.join(1, "a", ("127.0.0.1", 1), True, True, 0.0)
    b = server.clients.join(2, "b", ("127.0.0.1", 2), True, True, 0.0)
    assert server.clients.join(1, "a", ("127.0.0.1", 1), True, True, 0.5) is a
    session_a = server.sessions.get(a.session_token)
    run_tick(server)
    server.clients.leave(session_a, "leave", 0.0)
    outbox = run_tick(server)
    kinds = [type(decode_datagram(e)[0]) for e in outbox.events]
    assert kinds[-1] is RemoveEntityPdu
    assert server.table.publisher.count == server.world.count == len(server.table.marking)
    row = server.world.row(b.avatar.entity - 1)
    assert server.table.marking[row] == b"b"
    assert server.table.entity_kind[row] == 3  # lifeform


def test_expired_session_is_removed(world_source) -> None:
    server = _server(world_source, timeout=2.0)
    server.clients.join(1, "a", ("127.0.0.1", 1), True, True, 0.0)
    assert server.clients.expire(1.0) == [] and len(server.sessions) == 1
    assert len(server.clients.expire(2.5)) == 1 and len(server.sessions) == 0


def test_collisions_become_sequenced_collision_pdus(world_source) -> None:
    server = _server(world_source)
    events = []
    for _ in range(90):  # crates settle, balls roll down the ramp and hit things
        events += run_tick(server).events
    pdus = [decode_datagram(e) for e in events]
    collisions = [p[0] for p in pdus if isinstance(p[0], CollisionPdu)]
    assert collisions
    assert [p[1].sequence for p in pdus] == list(range(1, len(pdus) + 1))
    assert all(c.issuing_entity_id.site == 1 for c in collisions)


def test_avatar_creation_is_an_event(world_source) -> None:
    server = _server(world_source)
    server.clients.join(1, "a", ("127.0.0.1", 1), True, True, 0.0)
    (event,) = run_tick(server).events[:1]
    assert isinstance(decode_datagram(event)[0], CreateEntityPdu)


# --------------------------------------------------------------------------- devices


def test_haptic_tool_pushes_a_ball_and_gets_force_feedback(world_source) -> None:
    server = _server(world_source)
    welcome = server.clients.join(1, "h", ("127.0.0.1", 9), False, True, 0.0)
    session = server.sessions.get(welcome.session_token)
    ball = server.loaded.bodies["ball-08"]  # r = 0.15 m, resting on the hall floor
    start = server.world.position[server.world.row(ball)].copy()
    feedback = []
    for i in range(60):  # the tool tip moves from beside the ball into it, along +x
        tip = (start[0] - 0.4 + 0.01 * i, start[1], start[2])
        server.haptic_state(session, HapticStatePdu(
            entity_id=EntityId(2, 1, 1), tool_position=tip, tool_orientation=(0, 0, 0, 1),
            tool_velocity=(0.6, 0, 0), commanded_force=(0, 0, 0), timestamp=i / 60))
        for address, datagrams in run_tick(server).unicast:
            feedback += [p for d in datagrams for p in decode_datagram(d)
                         if isinstance(p, ForceFeedbackPdu) and address == ("127.0.0.1", 9)]
    assert feedback, "no ForceFeedback while the tool pressed into the ball"
    first = feedback[0]
    assert first.entity_id == EntityId(2, 1, 1) and first.force[0] > 0.0  # towards the ball
    assert first.contact_normal[0] > 0.5  # from the tool to the ball: +x
    assert all(np.linalg.norm(f.force) <= 40.0 + 1e-6 for f in feedback)
    assert server.world.position[server.world.row(ball)][0] > start[0] + 0.05  # pushed
    server.clients.leave(session, "leave", 0.0)
    assert server.table.publisher.count == server.world.count


def test_tracked_head_and_hands_drive_bodies(world_source) -> None:
    server = _server(world_source)
    welcome = server.clients.join(1, "t", ("127.0.0.1", 9), True, True, 0.0)
    session = server.sessions.get(welcome.session_token)
    head = tuple(server.world.position[server.world.row(welcome.avatar.entity - 1)])
    sensors = tuple(TrackerSensor(sensor=k, position=(head[0] + 0.3 * k, head[1] + 0.2,
                                                      head[2] + 0.1 * k),
                                  orientation=(0, 0, 0, 1), timestamp=0.0) for k in range(3))
    pdu = TrackerStatePdu(entity_id=welcome.avatar, sensors=sensors)
    assert server.tracker_state(session, pdu)
    assert not server.tracker_state(session, pdu.replace(entity_id=EntityId(1, 1, 1)))
    creates = [decode_datagram(e)[0] for e in run_tick(server).events]
    assert sum(isinstance(c, CreateEntityPdu) for c in creates) == 3  # avatar + two hands
    for _ in range(10):
        server.tracker_state(session, pdu)
        run_tick(server)
    for k, body in [(0, welcome.avatar.entity - 1), *session.hands.items()]:
        position = server.world.position[server.world.row(body)]
        assert np.allclose(position, sensors[k].position, atol=1e-6)
    server.clients.leave(session, "leave", 0.0)
    removes = [decode_datagram(e)[0] for e in run_tick(server).events]
    assert sum(isinstance(r, RemoveEntityPdu) for r in removes) == 3


def test_bodies_that_leave_the_world_are_removed_and_announced(world_source) -> None:
    server = _server(world_source)
    crate = server.loaded.bodies["crate-03"]
    server.world.position[server.world.row(crate)] = (2.0e5, 0.0, 0.0)
    removed = [decode_datagram(e)[0] for e in run_tick(server).events]
    assert [r.receiving_id.entity for r in removed if isinstance(r, RemoveEntityPdu)] == [
        crate + 1]
    assert crate not in server.world and server.table.publisher.count == server.world.count
    assert server.metrics.totals["rejects_body_left_world"] == 1


def test_client_input_beyond_the_world_is_refused(world_source) -> None:
    server = _server(world_source)
    welcome = server.clients.join(1, "t", ("127.0.0.1", 9), True, True, 0.0)
    session = server.sessions.get(welcome.session_token)
    far = TrackerSensor(sensor=0, position=(1e9, 0, 0), orientation=(0, 0, 0, 1), timestamp=0.0)
    with pytest.raises(OutOfWorld):
        server.tracker_state(session, TrackerStatePdu(entity_id=welcome.avatar, sensors=(far,)))


def test_status_lines_put_the_known_stats_first() -> None:
    lines = format_status({"zeta": 1.0, "tick_p99_ms": 3.25, "tick_hz": 60.0})
    assert [line.split()[0] for line in lines] == ["tick_hz", "tick_p99_ms", "zeta"]
    assert lines[1].split()[1] == "3.25"


def test_joins_beyond_max_clients_are_refused(world_source) -> None:
    server = _server(world_source, max_clients=2)
    for nonce in (1, 2):  # both answered their Welcome (a pending one would make room)
        welcome = server.clients.join(nonce, "ab"[nonce - 1], ("127.0.0.1", nonce), True, True, 0.0)
        server.sessions.promote(server.sessions.get(welcome.session_token))
    with pytest.raises(SessionLimitError):
        server.clients.join(3, "c", ("127.0.0.1", 3), True, True, 0.0)
    repeat = server.clients.join(1, "a", ("127.0.0.1", 1), True, True, 0.1)
    assert repeat.nonce == 1  # a repeat is fine


def test_chat_signal_is_announced_unchanged_only_from_the_own_avatar(world_source) -> None:
    server = _server(world_source)
    a = server.clients.join(1, "a", ("127.0.0.1", 1), True, True, 0.0)
    b = server.clients.join(2, "b", ("127.0.0.1", 2), True, True, 0.0)
    session = server.sessions.get(a.session_token)
    line = SignalPdu(entity_id=a.avatar, encoding_scheme=0x4000, data=b"hallo")
    assert server.clients.chat(session, line)
    assert not server.clients.chat(session, line.replace(entity_id=b.avatar))
    events = [decode_datagram(e)[0] for e in run_tick(server).events]
    assert [e for e in events if isinstance(e, SignalPdu)] == [line]


def test_the_group_answering_an_intent_is_sent_first(world_source) -> None:
    """An avatar's new velocity is news a client waits for: its group leads the tick's
    multicast sends, ahead of groups that only carry dead-reckoning updates."""
    server = _server(world_source)
    welcome = server.clients.join(1, "a", ("127.0.0.1", 1), True, True, 0.0)
    for _ in range(3):
        run_tick(server)
    session = server.sessions.by_nonce(("127.0.0.1", 1), 1)
    first = None
    for _ in range(40):  # until some other group also publishes in the tick of the intent
        assert server.avatar_control(session, welcome.avatar, (1.2, 0.0, 0.0), 0.0)
        outbox = run_tick(server)
        server.avatar_control(session, welcome.avatar, (0.0, 0.0, 0.0), 0.0)
        run_tick(server)
        if len(outbox.multicast) > 1:
            first = outbox.multicast[0]
            break
    assert first is not None, "no tick published another group beside the avatar's"
    ids = np.concatenate([decode_entity_states(d).entity_id[:, 2] for d in first[1]])
    assert welcome.avatar.entity in ids.tolist()


def test_the_tick_answers_an_intent_before_the_worlds_publication(world_source) -> None:
    """The tick's answers are sent before the rest is published: an avatar whose intent
    the step applied is in them with its new velocity, and the full pass does not repeat
    it; a relayed client still gets it, with the full pass's unicast."""
    server = _server(world_source)
    welcome = server.clients.join(1, "a", ("127.0.0.1", 1), True, True, 0.0)
    relayed = server.clients.join(2, "r", ("127.0.0.1", 2), True, False, 0.0)
    for _ in range(3):
        run_tick(server)
    session = server.sessions.by_nonce(("127.0.0.1", 1), 1)
    assert server.avatar_control(session, welcome.avatar, (1.25, 0.0, 0.0), 0.0)
    sent = []
    tick = run_tick(server, send=lambda part: sent.append(len(part.multicast)))
    early, rest = tick.answers, tick.published
    assert sent == [len(early.multicast), len(rest.multicast)]  # handed over in that order
    states = [decode_entity_states(d) for _, ds, _ in early.multicast for d in ds]
    ids = np.concatenate([s.entity_id[:, 2] for s in states]).tolist()
    assert ids.count(welcome.avatar.entity) == 1
    mine = next(s for s in states if welcome.avatar.entity in s.entity_id[:, 2].tolist())
    row = mine.entity_id[:, 2].tolist().index(welcome.avatar.entity)
    assert mine.linear_velocity[row].tolist() == pytest.approx([1.25, 0.0, 0.0])
    assert welcome.avatar.entity not in _published(rest).tolist()
    relay = [decode_entity_states(d).entity_id[:, 2] for a, ds in rest.unicast
             if a == ("127.0.0.1", 2) for d in ds]
    assert relayed.avatar is not None
    assert welcome.avatar.entity in np.concatenate(relay).tolist()


def test_relayed_entity_states_are_counted_as_pdus_with_tracked_heads(world_source) -> None:
    """A tracked head makes an avatar's Entity State 176 bytes, not 144: the relay's
    EntityStatePdu count is the PDUs it bundled, whatever their sizes."""
    server = _server(world_source)
    welcomes = [server.clients.join(i, f"r{i}", ("127.0.0.1", 100 + i), True, False, 0.0)
                for i in range(8)]
    nod = (float(np.sin(0.15)), 0.0, 0.0, float(np.cos(0.15)))  # 17 degrees about x
    for welcome in welcomes:
        session = server.sessions.get(welcome.session_token)
        spot = server.world.position[server.world.row(session.avatar)]
        sensor = TrackerSensor(sensor=0, position=tuple(spot.tolist()), orientation=nod,
                               timestamp=0.0)
        assert server.tracker_state(session, TrackerStatePdu(entity_id=welcome.avatar,
                                                             sensors=(sensor,)))
    out = run_tick(server)
    relayed = [d for part in (out.answers, out.published) for _, ds in part.unicast
               for d in ds if d[2] == 1]  # bundles of Entity State PDUs
    pdus = sum(len(unbundle(d)) for d in relayed)
    assert any(len(p) == 176 for d in relayed for p in unbundle(d))
    assert sum(len(d) // 144 for d in relayed) != pdus  # what counting by bytes got wrong
    assert out.answers.kinds["EntityStatePdu"] + out.published.kinds["EntityStatePdu"] == pdus


def test_every_stage_of_the_tick_is_timed(world_source) -> None:
    """The timings the tick watch, the metrics and the benchmark read: one per stage,
    physics apart from the rest, the sends included when there is a ``send``."""
    server = _server(world_source)
    sent = []
    out = run_tick(server, 2, send=sent.append)
    assert sent == [out.answers, out.published]
    assert set(out.timings.seconds) == set(STAGES)
    assert out.timings.seconds["step"] > 0.0 and out.timings.seconds["send"] > 0.0

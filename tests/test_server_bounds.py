"""Per-session structures are bounded (issue #24, item 3): TrackerState sensor ids are
checked before any body is made (150 datagrams of negative ids made 6,000 hand bodies and
froze the server), a session has at most two hands, one tool, and ``max_owned_per_session``
owned objects."""

from __future__ import annotations

import asyncio
import logging

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.client.status import query_status
from dve.protocol.enums import TransferRole
from dve.protocol.extension import HapticStatePdu, TrackerSensor, TrackerStatePdu
from dve.protocol.logs import EventLog, RateLimitedLog
from dve.protocol.pdus import TransferOwnershipPdu
from dve.protocol.session.auth import sign
from dve.server.app import HAND_SENSORS, InvalidSensor, Server, load_server_world
from dve.server.config import ServerSettings
from dve.server.control import ControlHandler
from dve.sim import BodyKind

from test_server_support import CONTROL, DEFAULT_WORLD_ENTITIES, TestClient, run_server

ADDRESS = ("127.0.0.1", 40000)


@pytest.fixture(scope="module")
def world_source():
    return load_server_world(None)


def _server(world_source, **changes):
    loaded, world_hash = load_server_world(None)
    server = Server(ServerSettings(**changes), loaded, world_hash)
    welcome = server.clients.join(1, "t", ADDRESS, True, True, 0.0)
    return server, server.sessions.get(welcome.session_token)


def _sensors(ids, at=(2.0, -6.0, 1.5)) -> tuple[TrackerSensor, ...]:
    return tuple(TrackerSensor(sensor=i, position=at, orientation=(0, 0, 0, 1), timestamp=0.0)
                 for i in ids)


def test_negative_sensor_ids_make_no_bodies_through_the_control_port(world_source) -> None:
    server, session = _server(world_source)
    handler = ControlHandler(server, RateLimitedLog(EventLog(logging.getLogger("t"))), 0.0)
    bodies = server.world.count
    token = session.token
    for n in range(150):  # the attack: 150 datagrams, 40 sensors each
        pdu = TrackerStatePdu(entity_id=session.welcome.avatar,
                              sensors=_sensors(range(-40 * (n + 1), -40 * n)))
        handler.handle(sign(pdu.encode(), token, n + 1, None), ADDRESS, 0.01 * n)
    assert server.world.count == bodies and session.hands == {}
    assert server.metrics.totals["rejects_unusable_input"] == 150


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(st.integers(-(2**31), 2**31), max_size=64), max_size=8))
def test_any_sensor_ids_give_at_most_two_hands(world_source, reports) -> None:
    server, session = _server(world_source)
    bodies = server.world.count
    for ids in reports:
        pdu = TrackerStatePdu(entity_id=session.welcome.avatar, sensors=_sensors(ids))
        try:
            assert server.tracker_state(session, pdu)
        except InvalidSensor:
            assert any(not 0 <= i < 64 for i in ids)
            continue
        assert all(0 <= i < 64 for i in ids)
    assert set(session.hands) <= set(HAND_SENSORS)
    assert server.world.count == bodies + len(session.hands)


def test_sensors_beyond_the_hands_are_ignored(world_source) -> None:
    server, session = _server(world_source)
    bodies = server.world.count
    pdu = TrackerStatePdu(entity_id=session.welcome.avatar, sensors=_sensors(range(10)))
    assert server.tracker_state(session, pdu)
    assert sorted(session.hands) == [1, 2] and server.world.count == bodies + 2


def test_a_session_has_one_tool_however_often_it_reports(world_source) -> None:
    server, session = _server(world_source)
    bodies = server.world.count
    for i in range(50):
        server.haptic_state(session, HapticStatePdu(
            entity_id=session.welcome.avatar, tool_position=(2.0, -5.0, 1.0 + 0.01 * i),
            tool_orientation=(0, 0, 0, 1), tool_velocity=(0, 0, 0),
            commanded_force=(0, 0, 0), timestamp=0.0))
    assert len(server.haptics.tools) == 1 and server.world.count == bodies + 1


def test_owned_objects_are_bounded_per_session(world_source) -> None:
    server, session = _server(world_source, max_owned_per_session=3)
    dynamic = [int(b) for b in server.world.id[server.world.kind == BodyKind.DYNAMIC]]
    acks = [server.clients.transfer(session, TransferOwnershipPdu(
        transfer_type=TransferRole.REQUEST, request_id=i,
        transfer_entity_id=server.table.entity_id(body)))
        for i, body in enumerate(dynamic[:5])]
    assert [a.response_flag for a in acks] == [1, 1, 1, 2, 2]
    assert len(session.owned) == 3
    assert server.metrics.totals["rejects_ownership_owned_limit"] == 2
    again = server.clients.transfer(session, TransferOwnershipPdu(  # what it owns stays granted
        transfer_type=TransferRole.REQUEST, request_id=9,
        transfer_entity_id=server.table.entity_id(dynamic[0])))
    assert again.response_flag == 1


@pytest.mark.netns
async def test_negative_sensor_ids_do_not_grow_the_real_world(netns) -> None:
    with run_server(netns, "--tick-hz", "30") as server:
        async with TestClient.connect("tracker", multicast=False) as client:
            welcome = await client.join(multicast=False)
            for n in range(150):
                await client.send(TrackerStatePdu(entity_id=welcome.avatar,
                                                  sensors=_sensors(range(-40 * (n + 1),
                                                                         -40 * n))))
            assert (await client.heartbeat(1)).sequence == 1  # answered after all 150
            stats = await asyncio.to_thread(query_status, CONTROL)
        assert server.process.poll() is None
    assert stats["entities"] == DEFAULT_WORLD_ENTITIES + 1  # the avatar, no hand
    assert stats["rejects"] >= 150

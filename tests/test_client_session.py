"""The client library against an in-test fake server, inside a private network namespace.

Every wait is bounded (``eventually``), so a broken client fails instead of hanging.
"""

from __future__ import annotations

import asyncio
import time
from functools import partial

import numpy as np
import pytest

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.errors import ServerTimeout
from dve.client.remote import entity_key
from dve.protocol.pdus import CreateEntityPdu, RemoveEntityPdu, SignalPdu
from dve.protocol.records import EntityId

from client_fake_server import FakeServer
from netns import NetNamespace
from waiting import eventually as wait_until

pytestmark = pytest.mark.netns
WAIT_S = 5.0


eventually = partial(wait_until, timeout=WAIT_S)


def config_for(server: FakeServer, **changes) -> ClientConfig:
    return ClientConfig(control_port=server.control_port, join_timeout=2.0, **changes)


@pytest.fixture
async def server(netns: NetNamespace):
    fake = await FakeServer.start()
    yield fake
    await fake.close(stop_freeze=False)


async def test_join_heartbeat_and_trailer(server: FakeServer) -> None:
    async with Client(config_for(server, name="obs")) as client:
        assert client.welcome is not None and client.welcome.avatar is None
        assert client.stats.join_latency is not None and client.stats.join_latency >= 0
        await eventually(lambda: client.session.rtt is not None, what="heartbeat echo")
        assert server.rejects == {}
        await eventually(lambda: any(p.__class__.__name__ == "InterestPdu"
                                     for p in server.received), what="Interest")
    await eventually(lambda: not server.sessions, what="Leave")


async def test_no_server_times_out_naming_the_address(netns: NetNamespace) -> None:
    config = ClientConfig(control_port=3999, join_timeout=0.4)
    started = time.monotonic()
    with pytest.raises(ServerTimeout, match=r"127\.0\.0\.1:3999 within 0\.4 s"):
        async with Client(config):
            pass
    assert time.monotonic() - started < 2.0


async def test_late_join_snapshot_then_live_without_gap_or_duplicate(server: FakeServer) -> None:
    a = server.spawn((1.0, 2.0, 0.0), (1.0, 0.0, 0.0), b"crate")
    for n in range(3):
        await server.announce(CreateEntityPdu(receiving_id=EntityId(1, 1, 900 + n)))
    server.hold_snapshot.clear()  # events keep coming while the snapshot is on its way
    client = Client(config_for(server))
    seen: list[int] = []
    client.listeners.append(
        lambda pdu: seen.append(pdu.receiving_id.entity) if isinstance(pdu, CreateEntityPdu)
        else None)
    starting = asyncio.create_task(client.start())
    await eventually(lambda: server.snapshot_requests == 1, what="snapshot request")
    for n in range(3, 6):
        await server.announce(CreateEntityPdu(receiving_id=EntityId(1, 1, 900 + n)))
    server.hold_snapshot.set()
    await asyncio.wait_for(starting, WAIT_S)
    try:
        for n in range(6, 9):
            await server.announce(CreateEntityPdu(receiving_id=EntityId(1, 1, 900 + n)))
        await eventually(lambda: len(seen) >= 3, what="live events")
        await asyncio.sleep(0.1)
        assert seen == [906, 907, 908]  # 900-905 are in the snapshot; nothing twice
        frame = client.frame()
        row = frame.find(entity_key(a))
        assert row >= 0 and frame.marking[row] == b"crate"
        assert client.recovery.duplicates() == 0
    finally:
        await client.close()


async def test_live_entities_are_dead_reckoned_and_smoothed(server: FakeServer) -> None:
    mover = server.spawn((0.0, 0.0, 0.0), (2.0, 0.0, 0.0))
    async with Client(config_for(server)) as client:
        for _ in range(5):
            await server.publish_states(0.05)
            await asyncio.sleep(0.05)
        truth = server.world.position[server.world.row(mover)]
        await asyncio.sleep(0.2)  # no update for 0.2 s: dead reckoning carries it on
        frame = client.frame()
        shown = frame.position[frame.find(entity_key(mover))]
        expected = truth + np.array([2.0, 0.0, 0.0]) * 0.2
        assert np.linalg.norm(shown - expected) < 0.15
        assert client.summary()["pdus_per_s"] > 0


async def test_lost_event_is_recovered_by_nack(server: FakeServer) -> None:
    async with Client(config_for(server)) as client:
        seen: list[int] = []
        client.listeners.append(
            lambda pdu: seen.append(pdu.receiving_id.entity)
            if isinstance(pdu, CreateEntityPdu) else None)
        await server.announce(CreateEntityPdu(receiving_id=EntityId(1, 1, 1)))
        await server.announce(CreateEntityPdu(receiving_id=EntityId(1, 1, 2)), lose=True)
        await server.announce(CreateEntityPdu(receiving_id=EntityId(1, 1, 3)))
        await eventually(lambda: len(seen) == 3, what="recovered event")
        assert seen == [1, 2, 3]
        assert server.nacks and server.nacks[0].ranges == ((2, 2),)
        assert client.stats.resyncs == 0 and server.snapshot_requests == 1


async def test_gone_forces_a_snapshot_resync(server: FakeServer) -> None:
    victim = server.spawn((5.0, 5.0, 0.0))
    async with Client(config_for(server)) as client:
        assert client.frame().find(entity_key(victim)) >= 0
        server.world.remove(victim)
        await server.announce(RemoveEntityPdu(receiving_id=victim), lose=True)
        server.forget_history_before(server.sequence + 1)
        await server.announce(CreateEntityPdu(receiving_id=EntityId(1, 1, 77)))
        await eventually(lambda: client.stats.resyncs >= 1, what="re-sync")
        await eventually(lambda: client.frame().find(entity_key(victim)) < 0,
                         what="snapshot without the removed entity")
        assert server.snapshot_requests == 2


async def test_rejoins_after_stop_freeze_and_restart(netns: NetNamespace) -> None:
    first = await FakeServer.start()
    port = first.control_port
    first.spawn((1.0, 0.0, 0.0))
    client = Client(ClientConfig(control_port=port, join_timeout=2.0))
    await client.start()
    try:
        old_token = client.welcome.session_token
        assert len(client.frame()) == 1
        await first.close(stop_freeze=True)
        await eventually(lambda: not client.session.joined, what="Stop/Freeze")
        assert len(client.frame()) == 0
        second = await FakeServer.start(control_port=port)
        try:
            second.spawn((2.0, 0.0, 0.0))
            second.spawn((3.0, 0.0, 0.0))
            await eventually(lambda: client.session.joined and len(client.frame()) == 2,
                             what="rejoin")
            assert client.welcome.session_token != old_token
            assert client.stats.rejoins == 1 and client.failure is None
        finally:
            await second.close(stop_freeze=False)
    finally:
        await client.close()


async def test_cell_groups_follow_the_focus(server: FakeServer) -> None:
    near = server.spawn((10.0, 10.0, 0.0))
    far = server.spawn((510.0, 10.0, 0.0))  # 20 cells away: a group this client never joins
    async with Client(config_for(server, view_radius=25.0)) as client:
        server.world.position[:] = [[10.0, 10.0, 0.0], [510.0, 10.0, 0.0]]
        client.remote.reset()
        await server.publish_states()
        await eventually(lambda: client.frame().find(entity_key(near)) >= 0, what="near entity")
        await asyncio.sleep(0.1)
        assert client.frame().find(entity_key(far)) < 0
        client.set_focus((505.0, 5.0, 0.0))
        await asyncio.sleep(0.1)
        client.remote.reset()
        await server.publish_states()
        await eventually(lambda: client.frame().find(entity_key(far)) >= 0, what="far entity")
        await asyncio.sleep(0.1)
        assert client.frame().find(entity_key(near)) < 0  # its group was left
        interest = server.sessions.get(client.welcome.session_token).interest_groups
        assert interest and interest == {int(g) for g in client.membership.subscribed()}


async def test_avatar_control_and_chat_between_overlapping_auras(server: FakeServer) -> None:
    async with Client(config_for(server, name="ann", wants_avatar=True, view_radius=10.0)) as ann, \
            Client(config_for(server, name="bob", wants_avatar=True, view_radius=10.0)) as bob:
        await server.publish_states()
        await eventually(lambda: len(ann.frame()) == 2 and len(bob.frame()) == 2, what="avatars")
        heard: list[str] = []
        bob.listeners.append(
            lambda pdu: heard.append(pdu.data.decode()) if isinstance(pdu, SignalPdu) else None)
        await ann.say("hello bob")
        await eventually(lambda: heard == ["hello bob"], what="chat")
        await ann.control_avatar((1.0, 0.0, 0.0))
        await eventually(
            lambda: server.world.velocity[server.world.row(ann.welcome.avatar)][0] == 1.0,
            what="avatar control")

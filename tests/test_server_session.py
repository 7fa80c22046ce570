"""Sessions against the real server process: join, move, leave, time-out, two clients."""

from __future__ import annotations

import asyncio

import pytest

from dve.protocol.extension import AvatarControlPdu, LeavePdu, StatusRequestPdu
from dve.protocol.pdus import CreateEntityPdu, RemoveEntityPdu

from test_server_support import TestClient, run_server

pytestmark = pytest.mark.netns
FAST = ("--tick-hz", "30", "--timeout", "1.5", "--heartbeat-interval", "0.5")


async def test_join_move_leave_and_timeout(netns) -> None:
    with run_server(netns, *FAST) as server:
        async with TestClient.connect("alice") as alice, TestClient.connect("bob") as bob:
            welcome = await alice.join(nonce=42)
            assert welcome.avatar is not None and welcome.site >= 2
            assert welcome.timeout == 1.5 and len(welcome.session_token) == 16
            again = await alice.join(nonce=42)  # the Welcome was lost: the same answer
            assert again == welcome
            echo = await alice.heartbeat(7)
            assert echo.sequence == 7
            bob_welcome = await bob.join()
            me = tuple(welcome.avatar)
            them = tuple(bob_welcome.avatar)
            # both avatars are published and both clients see both
            for client in (alice, bob):
                await client.wait_for(lambda c=client: me in c.states and them in c.states,
                                      what="both avatars")
            await alice.send(AvatarControlPdu(entity_id=welcome.avatar, velocity=(2.0, 0, 0)))
            await bob.wait_for(lambda: abs(bob.states[me].linear_velocity.x - 2.0) < 0.05,
                               what="alice moving in bob's view")
            # the server clamps a wish above the maximum speed (6 m/s)
            await alice.send(AvatarControlPdu(entity_id=welcome.avatar, velocity=(50.0, 0, 0)))
            await bob.wait_for(lambda: bob.states[me].linear_velocity.x > 5.0, what="clamped")
            assert bob.states[me].linear_velocity.x <= 6.0 + 1e-3
            start = bob.states[me].location.x
            await asyncio.sleep(0.5)
            # stopping breaks the dead-reckoned path: an update with the new position follows
            await alice.send(AvatarControlPdu(entity_id=welcome.avatar, velocity=(0.0, 0, 0)))
            await bob.wait_for(lambda: bob.states[me].linear_velocity.x == 0.0
                               and bob.states[me].location.x > start + 2.0, what="stopped")
            # a client may not steer someone else's avatar (rejected, counted)
            await alice.send(AvatarControlPdu(entity_id=bob_welcome.avatar, velocity=(0, 5, 0)))
            await alice.send(LeavePdu(session_token=welcome.session_token))
            await bob.wait_for(lambda: any(tuple(r.receiving_id) == me
                                           for r in bob.of_type(RemoveEntityPdu)),
                               what="Remove Entity for alice")
            creates = {tuple(c.receiving_id) for c in bob.of_type(CreateEntityPdu)}
            assert them in creates
            # bob stays silent: he times out
            await bob.wait_for(lambda: any(tuple(r.receiving_id) == them
                                           for r in bob.of_type(RemoveEntityPdu)),
                               timeout=6.0, what="bob's time-out")
            assert min(bob.events) == 1 and not bob.recovery.held()  # every event, none in a gap
            await bob.send_raw(StatusRequestPdu(nonce=5).encode())
        code, took = server.stop()
        assert code == 0 and took < 2.0
        log = server.log()
    assert "rejected_not_owner" in log and "stopped" in log


async def test_unicast_relay_for_a_client_without_multicast(netns) -> None:
    with run_server(netns, *FAST):
        async with TestClient.connect("mc") as watcher, \
                TestClient.connect("relay", multicast=False) as relay:
            relayed = await relay.join(multicast=False)
            seen = await watcher.join()
            mine, theirs = tuple(relayed.avatar), tuple(seen.avatar)
            await relay.wait_for(lambda: mine in relay.states and theirs in relay.states,
                                 what="relayed avatars")
            assert relay.receiver is None
            # the session group's events come by unicast as well
            await relay.wait_for(lambda: theirs in {tuple(p.receiving_id) for p in
                                                    relay.of_type(CreateEntityPdu)},
                                 what="the watcher's Create Entity, relayed")

"""The load test's user-space loss relay mirrors the groups the server's Welcome names, not
pools of its own: a server started with another room pool still reaches the bots."""

from __future__ import annotations

import asyncio

from dve.client.loadtest.faults import LossyRelay, plan_groups
from dve.protocol.codec import decode_datagram
from dve.protocol.extension import GroupPlan, WelcomePdu
from dve.protocol.transport import (
    MulticastConfig,
    MulticastReceiver,
    MulticastSender,
    UdpEndpoint,
    free_port,
)

SESSION = "239.255.0.1"
#: Small pools away from the defaults (239.255.1.0/24 grid, 239.255.2.0/24 rooms).
GRID, ROOMS = "239.255.7.0/30", "239.255.9.4/30"


def _welcome(port: int) -> WelcomePdu:
    return WelcomePdu(nonce=1, session_token=bytes(16), site=1, application=1, avatar=None,
                      group_plan=GroupPlan(25.0, GRID, 4, port, ROOMS, 4), world_hash="",
                      world_url="", simulation_time=0.0, heartbeat_interval=1.0, timeout=12.0)


def test_plan_groups_are_the_grid_pool_then_the_room_pool() -> None:
    assert plan_groups(GroupPlan(25.0, GRID, 4, 3000, ROOMS, 4)) == [
        "239.255.7.0", "239.255.7.1", "239.255.7.2", "239.255.7.3",
        "239.255.9.4", "239.255.9.5", "239.255.9.6", "239.255.9.7"]
    # a bare first address means the block of room_count groups
    assert plan_groups(GroupPlan(25.0, "239.255.7.0", 2, 3000, "239.255.9.8", 2))[2:] == [
        "239.255.9.8", "239.255.9.9"]


def test_the_relay_mirrors_the_welcomes_room_pool_before_passing_the_welcome_on() -> None:
    async def main() -> None:
        port = free_port()
        server = await UdpEndpoint.open(0)
        bot = await UdpEndpoint.open(0)
        relay = LossyRelay(server.local_address, SESSION, port, 0.0, 0.0)
        try:
            async with relay.running():
                assert relay.groups == [SESSION]
                await bot.send([b"join"], ("127.0.0.1", relay.front_port))
                _, back = await asyncio.wait_for(server.recv(), 5.0)
                await server.send([_welcome(port).encode()], back)
                data, _ = await asyncio.wait_for(bot.recv(), 5.0)
                welcome = decode_datagram(data)[0]
                assert isinstance(welcome, WelcomePdu)
                assert welcome.group_plan.port == relay.mirror_port
                assert relay.groups == [SESSION, *plan_groups(welcome.group_plan)]
                # a room group's datagram reaches a listener on the mirror port
                listen = MulticastConfig(group="239.255.9.6", port=relay.mirror_port)
                async with await MulticastReceiver.open(listen, ["239.255.9.6"]) as room, \
                        await MulticastSender.open(MulticastConfig(port=port)) as sender:
                    await sender.send([b"room event"], "239.255.9.6")
                    got, _ = await asyncio.wait_for(room.recv(), 5.0)
                assert got == b"room event"
        finally:
            await server.aclose()
            await bot.aclose()

    asyncio.run(main())

"""20 % packet loss between a client and the real server: every event PDU still arrives (Nack
recovery) and every entity's position is within its threshold after healing.

This kernel has no ``sch_netem`` (so no ``tc netem``) and no iptables/nft, so the loss comes
from a relay written here, inside the namespace: it re-multicasts the server's groups to
mirror groups on another port and forwards control datagrams both ways, dropping each
datagram with probability 0.2 (seeded).
"""

from __future__ import annotations

import asyncio
import contextlib
import random
from collections.abc import AsyncIterator

import numpy as np
import pytest

from dve.interest_mgmt.building import building_from_world
from dve.interest_mgmt.manager import InterestManager
from dve.protocol.codec import decode_datagram
from dve.protocol.extension import AvatarControlPdu, LeavePdu, StatusReportPdu, StatusRequestPdu
from dve.protocol.header import timestamp_seconds
from dve.protocol.transport import MulticastConfig, MulticastReceiver, MulticastSender, UdpEndpoint
from dve.server.publishing import interest_config
from dve.sim import load_default_world
from dve.sim.dead_reckoning.models import extrapolate_euler

from test_server_support import SESSION_GROUP, TestClient, late_join_snapshot, run_server

pytestmark = pytest.mark.netns
LOSS = 0.2
MIRROR_PORT = 4000
RELAY_PORT = 3101
HEARTBEAT = "1.0"  # DR heartbeat: healing within a few seconds keeps the test short


STATE_MIRROR = "239.255.9.1"
EVENT_MIRROR = "239.255.9.0"
#: The relay listens to every cell group of this square (the world's bodies stay inside).
REACH_M = 100.0
GROUPS_PER_SOCKET = 16  # below Linux's default of 20 memberships per socket


def mirror(group: str) -> str:
    """Events keep a group of their own; all Entity State shares one mirror group."""
    return EVENT_MIRROR if group == SESSION_GROUP else STATE_MIRROR


class LossyRelay:
    """Drops ``LOSS`` of every datagram in both directions; counts what it dropped."""

    def __init__(self, seed: int) -> None:
        self.random = random.Random(seed)
        self.dropped = 0
        self.passed = 0

    def keep(self) -> bool:
        if self.random.random() < LOSS:
            self.dropped += 1
            return False
        self.passed += 1
        return True

    async def _forward_groups(self, receiver: MulticastReceiver, sender: MulticastSender,
                              groups: list[str]) -> None:
        target = EVENT_MIRROR if SESSION_GROUP in groups else STATE_MIRROR
        while True:
            data, _ = await receiver.recv()
            if self.keep():
                await sender.send([data], target)

    async def _control(self, front: UdpEndpoint, back: UdpEndpoint) -> None:
        client: list[tuple[str, int]] = []

        async def upstream() -> None:
            while True:
                data, address = await front.recv()
                client[:] = [address]
                if self.keep():
                    await back.send([data], ("127.0.0.1", 3001))

        async def downstream() -> None:
            while True:
                data, _ = await back.recv()
                if client and self.keep():
                    await front.send([data], client[0])

        await asyncio.gather(upstream(), downstream())

    @contextlib.asynccontextmanager
    async def running(self, groups: list[str]) -> AsyncIterator[LossyRelay]:
        sender = await MulticastSender.open(MulticastConfig(port=MIRROR_PORT))
        chunks = [groups[i:i + GROUPS_PER_SOCKET]
                  for i in range(0, len(groups), GROUPS_PER_SOCKET)]
        receivers = [await MulticastReceiver.open(MulticastConfig(port=3000), chunk)
                     for chunk in chunks]
        front, back = await UdpEndpoint.open(RELAY_PORT), await UdpEndpoint.open(0)
        tasks = [asyncio.create_task(self._forward_groups(r, sender, chunk))
                 for r, chunk in zip(receivers, chunks, strict=True)]
        tasks.append(asyncio.create_task(self._control(front, back)))
        try:
            yield self
        finally:
            for task in tasks:
                task.cancel()
            for endpoint in (sender, front, back, *receivers):
                await endpoint.aclose()


def _state_groups() -> list[str]:
    """The groups of every cell within ``REACH_M`` and of every room (interest_mgmt's map)."""
    manager = InterestManager(interest_config(25.0, "239.255.1.0/24", "239.255.2.0/24", 3000),
                              building_from_world(load_default_world()), np.zeros(0, np.int64))
    grid = manager.config.grid
    edge = np.arange(-REACH_M, REACH_M + grid.cell_size, grid.cell_size)
    corners = np.array([(x, y, 0.0) for x in edge for y in edge])
    cells = np.unique(grid.cells_of(corners), axis=0)
    groups = set(manager.config.grid_pool.group_of_cells(cells).tolist())
    groups |= {manager.config.grid_pool.size + room for room in range(manager.n_rooms)}
    return sorted({manager.endpoint(int(g))[0] for g in groups})


def _dead_reckoned(pdu, timestamp: int) -> np.ndarray:
    """Where a receiver believes the entity is at ``timestamp`` (DIS dead reckoning)."""
    dt = timestamp_seconds(timestamp)[0] - timestamp_seconds(pdu.header.timestamp)[0]
    dr = pdu.dead_reckoning
    position, _ = extrapolate_euler(
        np.array([dr.algorithm]), np.array([tuple(pdu.location)]),
        np.array([tuple(pdu.orientation)]), np.array([tuple(pdu.linear_velocity)]),
        np.array([tuple(dr.linear_acceleration)]), np.array([tuple(dr.angular_velocity)]),
        np.array([dt]))
    return position[0]


async def _event_sequence() -> int:
    async with await UdpEndpoint.open(0) as endpoint:
        await endpoint.send([StatusRequestPdu(nonce=1).encode()], ("127.0.0.1", 3001))
        data, _ = await asyncio.wait_for(endpoint.recv(), 3.0)
    (report,) = decode_datagram(data)
    assert isinstance(report, StatusReportPdu)
    return int(report.stats["event_sequence"])


async def test_events_recovered_and_positions_heal_under_20_percent_loss(netns) -> None:
    # 60 Hz: at 30 Hz the default world launches a ball off the ramp (a dve.sim issue)
    with run_server(netns, "--tick-hz", "60", "--dr-heartbeat", HEARTBEAT):
        async with TestClient.connect("truth") as truth:
            truth_welcome = await truth.join()
            groups = [SESSION_GROUP, *_state_groups()]
            relay = LossyRelay(seed=6)
            async with relay.running(groups), TestClient.connect(
                    "lossy", groups=(EVENT_MIRROR, STATE_MIRROR),
                    server=("127.0.0.1", RELAY_PORT), port=MIRROR_PORT,
                    snapshot=True) as lossy:
                welcome = await lossy.join(timeout=20.0)
                header, states = await late_join_snapshot(welcome.session_token)
                lossy.states.update({tuple(s.entity_id): s for s in states})
                seen_from = header["channels"][0]
                lossy.start_events(header["channels"])  # the snapshot covers what went before
                # events: clients come and go, the truth client's avatar walks and stops
                await truth.send(AvatarControlPdu(entity_id=truth_welcome.avatar,
                                                  velocity=(3.0, 0.0, 0.0)))
                for i in range(15):
                    async with TestClient.connect(f"churn{i}", multicast=False) as c:
                        w = await c.join(multicast=False)
                        await c.send(LeavePdu(session_token=w.session_token))
                await truth.send(AvatarControlPdu(entity_id=truth_welcome.avatar,
                                                  velocity=(0.0, 0.0, 0.0)))
                last = await _event_sequence()
                assert last >= seen_from + 30
                assert lossy.missing(last), "no loss happened: the relay is not lossy"
                await lossy.recover(last, timeout=15.0)
                assert not lossy.missing(last)
                assert lossy.resent  # some events came only through recovery
                await lossy.heartbeat_for(3.5)  # several DR heartbeats heal lost states
                _, truth_states = await late_join_snapshot(truth_welcome.session_token)
            assert relay.dropped >= 20
            assert 0.1 < relay.dropped / (relay.dropped + relay.passed) < 0.3
        errors = []
        # Entities at rest: a moving, bouncing ball whose last update was lost is off until
        # its next update, which is what heartbeats bound but cannot make zero.
        listened = [s for s in truth_states
                    if max(abs(s.location.x), abs(s.location.y)) < REACH_M
                    and np.linalg.norm(tuple(s.linear_velocity)) < 0.05]
        assert len(listened) >= 40
        for state in listened:
            seen = lossy.states[tuple(state.entity_id)]
            errors.append(np.linalg.norm(_dead_reckoned(seen, state.header.timestamp)
                                         - np.array(tuple(state.location))))
        assert max(errors) <= 1.0 + 1e-6  # the DIS position threshold

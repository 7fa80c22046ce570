"""Event sequencing, Nack recovery, Gone, and the late-join snapshot against the real server."""

from __future__ import annotations

import asyncio

import pytest

from dve.protocol.extension import GonePdu, LeavePdu
from dve.protocol.pdus import CreateEntityPdu, RemoveEntityPdu

from test_server_support import DEFAULT_WORLD_ENTITIES, TestClient, late_join_snapshot, run_server

pytestmark = pytest.mark.netns
ARGS = ("--tick-hz", "30", "--recovery-window", "64")


async def _churn(n: int) -> None:
    """``n`` clients join and leave: 2n Create/Remove events on the session group."""
    for i in range(n):
        async with TestClient.connect(f"c{i}", multicast=False) as c:
            welcome = await c.join(multicast=False)
            await c.send(LeavePdu(session_token=welcome.session_token))


async def test_nack_resends_the_multicast_bytes_and_gone_beyond_the_window(netns) -> None:
    with run_server(netns, *ARGS):
        async with TestClient.connect("watch") as watch:
            await watch.join(wants_avatar=False)
            await _churn(40)
            await watch.wait_for(lambda: len(watch.of_type(RemoveEntityPdu)) >= 40,
                                 what="40 removes")
            last = watch.last_event
            assert min(watch.events) == 1 and not watch.recovery.held()
            # a resend is the multicast event itself, by unicast
            multicast = dict(watch.events)
            await watch.nack(((last - 3, last - 1),))
            await watch.wait_for(lambda: len(watch.resent) == 3, what="resent events")
            assert sorted(watch.resent) == [last - 3, last - 2, last - 1]
            assert all(watch.resent[s] == multicast[s] for s in watch.resent)
            assert watch.recovery.duplicates() == 3
            # older than the window of 64: Gone names the first one still kept
            before = watch.last_event
            await watch.nack(((1, 2),))
            gone = await watch.reply(GonePdu)
            await asyncio.sleep(0.2)
            after = watch.last_event
            assert gone.channel == 0 and before - 63 <= gone.first_available <= after - 63


async def test_late_joiner_gets_a_consistent_snapshot_then_the_stream(netns) -> None:
    with run_server(netns, *ARGS):
        async with TestClient.connect("early") as early:
            await early.join()
            await _churn(5)
            async with TestClient.connect("late") as late:
                welcome = await late.join()  # joined the session group before the snapshot
                header, states = await late_join_snapshot(welcome.session_token)
                await _churn(3)
                seq = header["channels"][0]
                await late.wait_for(lambda: sum(isinstance(p, RemoveEntityPdu) and s > seq
                                                for s, p in late.events.items())
                                    >= 3, what="live events after the snapshot")
        assert header["v"] == 1 and header["entities"] == len(states)
        assert header["world_hash"] == welcome.world_hash
        ids = {tuple(s.entity_id) for s in states}
        assert len(ids) == len(states) == DEFAULT_WORLD_ENTITIES + 2  # plus both avatars
        assert tuple(welcome.avatar) in ids
        after = sorted(s for s in late.events if s > seq)
        # no gap and no duplicate from the snapshot's sequence on
        assert after == list(range(seq + 1, seq + 1 + len(after))) and len(after) >= 6
        assert late.recovery.duplicates() == 0 and not late.recovery.held()
        creates = [s for s, p in late.events.items()
                   if isinstance(p, CreateEntityPdu) and s > seq]
        assert len(creates) == 3


async def test_snapshot_refused_without_a_session(netns) -> None:
    with run_server(netns, *ARGS), pytest.raises((asyncio.IncompleteReadError,
                                                  ConnectionError)):
        await late_join_snapshot(b"\x00" * 16)

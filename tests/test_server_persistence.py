"""SIGTERM writes a final snapshot and announces Stop/Freeze; --restore brings the world back."""

from __future__ import annotations

import pytest

from dve.protocol.enums import TransferRole, TransferType
from dve.protocol.pdus import AcknowledgePdu, StopFreezePdu, TransferOwnershipPdu
from dve.protocol.records import EntityId, Vector3Double, Vector3Float
from dve.server.app import WORLD_LIMIT, load_server_world
from dve.server.disk_snapshot import SnapshotScope, read_snapshot, snapshot_files
from dve.sim import load_default_world

from test_server_support import TestClient, late_join_snapshot, run_server

pytestmark = pytest.mark.netns
PLACE = (4.5, 6.5, 0.25)  # free floor in the hall


def _request(crate: EntityId, transfer_type: TransferType) -> TransferOwnershipPdu:
    return TransferOwnershipPdu(receiving_id=EntityId(1, 1, 0), request_id=transfer_type,
                                transfer_type=transfer_type, transfer_entity_id=crate)


def _location(states, entity: int) -> tuple[float, float, float]:
    return next(tuple(s.location) for s in states if s.entity_id.entity == entity)


async def test_sigterm_snapshot_and_restore(netns, tmp_path) -> None:
    folder = tmp_path / "snapshots"
    body = load_default_world().bodies["crate-05"]
    crate = EntityId(1, 1, body + 1)
    args = ("--tick-hz", "30", "--snapshot-dir", str(folder), "--snapshot-interval", "1")
    with run_server(netns, *args) as first:
        async with TestClient.connect("mover") as mover:
            welcome = await mover.join(wants_avatar=False)
            # carry the crate to a new place (the owner's Entity State moves it), let go
            await mover.send(_request(crate, TransferRole.REQUEST))
            assert (await mover.reply(AcknowledgePdu)).response_flag == 1
            await mover.wait_for(lambda: tuple(crate) in mover.states, what="crate state")
            state = mover.states[tuple(crate)]
            await mover.send(state.replace(location=Vector3Double(*PLACE),
                                           linear_velocity=Vector3Float()))
            await mover.send(_request(crate, TransferRole.RELEASE))
            assert (await mover.reply(AcknowledgePdu)).response_flag == 1
            await mover.wait_for(lambda: abs(mover.states[tuple(crate)].location.x - PLACE[0])
                                 < 0.05, what="the crate at its new place")
            # periodic snapshots appear while it runs (atomic: no temporary file left over)
            await mover.wait_for(lambda: len(snapshot_files(folder)) >= 2, timeout=6.0,
                                 what="periodic snapshots")
            code, took = first.stop()
            await mover.wait_for(lambda: mover.of_type(StopFreezePdu), what="Stop/Freeze")
        assert code == 0 and took < 2.0, first.log()[-2000:]
        last_sequence = mover.last_event
        assert isinstance(mover.events[last_sequence], StopFreezePdu)
    (newest, *_) = snapshot_files(folder)
    assert len(snapshot_files(folder)) <= 3 and not list(folder.glob(".*"))  # keeps 3
    loaded, world_hash = load_server_world(None)
    saved = read_snapshot(newest, loaded.world,
                          SnapshotScope.of(loaded.world, world_hash, WORLD_LIMIT))
    assert saved.sequences[0] == last_sequence  # the final snapshot follows Stop/Freeze
    with run_server(netns, *args, "--restore") as second:
        async with TestClient.connect("after") as watch:
            welcome = await watch.join(wants_avatar=False)
            header, states = await late_join_snapshot(welcome.session_token)
        second.stop()
    restored = _location(states, crate.entity)
    assert max(abs(a - b) for a, b in zip(restored, PLACE, strict=True)) < 0.05
    assert header["channels"][0] >= last_sequence  # the event stream continues, not restarts
    with run_server(netns, "--tick-hz", "30") as fresh:  # without --restore: the file's world
        async with TestClient.connect("fresh") as watch:
            welcome = await watch.join(wants_avatar=False)
            _, states = await late_join_snapshot(welcome.session_token)
        fresh.stop()
    assert abs(_location(states, crate.entity)[0] - PLACE[0]) > 1.0

"""Ownership grab/release (one owner at a time) and spoofed Entity State, real server."""

from __future__ import annotations

import pytest

from dve.protocol.enums import AcknowledgeFlag, AcknowledgeResponseFlag, TransferRole, TransferType
from dve.protocol.pdus import AcknowledgePdu, EntityStatePdu, TransferOwnershipPdu
from dve.protocol.records import EntityId, Vector3Double
from dve.sim import load_default_world

from test_server_support import TestClient, run_server

pytestmark = pytest.mark.netns
SERVER = (1, 1, 0)


def _request(entity: EntityId, transfer_type: TransferType,
             request_id: int) -> TransferOwnershipPdu:
    return TransferOwnershipPdu(originating_id=EntityId(), receiving_id=EntityId(*SERVER),
                                request_id=request_id, transfer_type=transfer_type,
                                transfer_entity_id=entity)


def _owner_events(client: TestClient, entity: EntityId) -> list[tuple[int, int, int]]:
    announced = [p for p in client.of_type(TransferOwnershipPdu)
                 if p.transfer_entity_id == entity]
    assert all(p.transfer_type == TransferType.PUSH_TRANSFER_ENTITY for p in announced)
    return [tuple(p.receiving_id) for p in announced]


async def test_grab_refuse_move_release_and_spoof(netns) -> None:
    crate = EntityId(1, 1, load_default_world().bodies["crate-00"] + 1)
    with run_server(netns, "--tick-hz", "30") as server:
        async with TestClient.connect("a") as a, TestClient.connect("b") as b:
            wa, wb = await a.join(), await b.join()
            await a.send(_request(crate, TransferRole.REQUEST, 11))
            ack = await a.reply(AcknowledgePdu)
            assert (ack.request_id, ack.response_flag, ack.acknowledge_flag) == (
                11, AcknowledgeResponseFlag.ABLE_TO_COMPLY, AcknowledgeFlag.TRANSFER_OWNERSHIP)
            await b.wait_for(lambda: _owner_events(b, crate) == [(wa.site, 1, 0)],
                             what="the grant announced")
            await b.send(_request(crate, TransferRole.REQUEST, 12))  # the lock is held: refused
            refused = await b.reply(AcknowledgePdu)
            assert (refused.request_id, refused.response_flag) == (
                12, AcknowledgeResponseFlag.UNABLE_TO_COMPLY)
            # the owner moves it with Entity State PDUs; everyone sees the move
            await b.wait_for(lambda: tuple(crate) in b.states, what="the crate's state")
            state = b.states[tuple(crate)]
            moved = state.replace(location=Vector3Double(4.0, 5.0, 0.25))
            await a.send(moved)
            await b.wait_for(lambda: abs(b.states[tuple(crate)].location.x - 4.0) < 0.2,
                             what="the owner's move")
            # a non-owner's Entity State for the crate or another's avatar is rejected
            await b.send(moved.replace(location=Vector3Double(9.0, 5.0, 0.25)))
            await b.send(EntityStatePdu(entity_id=wa.avatar, location=Vector3Double(0, 0, 9)))
            await a.send(_request(crate, TransferRole.RELEASE, 13))  # release
            released = await a.reply(AcknowledgePdu)
            assert (released.request_id, released.response_flag) == (
                13, AcknowledgeResponseFlag.ABLE_TO_COMPLY)
            await b.wait_for(lambda: _owner_events(b, crate)[-1:] == [SERVER], what="release")
            await b.send(_request(crate, TransferRole.REQUEST, 14))  # free again: granted to b
            assert ((await b.reply(AcknowledgePdu)).response_flag
                    == AcknowledgeResponseFlag.ABLE_TO_COMPLY)
            await a.wait_for(lambda: _owner_events(a, crate)[-1:] == [(wb.site, 1, 0)],
                             what="b's grant")
            assert abs(b.states[tuple(crate)].location.x - 4.0) < 0.5  # the spoof did nothing
            assert abs(a.states[tuple(wa.avatar)].location.z - 0.9) < 0.1
        server.stop()
        log = server.log()
    assert log.count("rejected_spoofed_entity_state") == 1  # the second is rate-limited in log

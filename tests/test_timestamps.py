"""Every PDU dve sends carries a real DIS timestamp (docs/SESSION_PROTOCOL.md, "Timestamps").

A client stamps what it sends with its wall clock, absolute (low bit 1); the server stamps
its events with its simulation time, relative (low bit 0), the chat it relays included.
"""

from __future__ import annotations

from dve.client.chat import chat_pdu
from dve.client.session import Session
from dve.protocol.bundle import unbundle
from dve.protocol.codec import decode, decode_datagram
from dve.protocol.enums import TransferRole
from dve.protocol.extension import AuthTrailerPdu, AvatarControlPdu, GroupPlan, WelcomePdu
from dve.protocol.header import dis_timestamp, with_timestamp
from dve.protocol.pdus import SignalPdu, TransferOwnershipPdu
from dve.protocol.records import EntityId
from dve.server.app import Server, load_server_world
from dve.server.config import ServerSettings

#: 05:02:03.25 UTC as the client's wall clock: 123.25 s past the hour.
WALL = 5 * 3600.0 + 123.25
STAMP = dis_timestamp(123.25, absolute=True)
ME = EntityId(2, 1, 7)


def _joined_session() -> tuple[Session, bytes]:
    session = Session("a", wants_avatar=True, multicast=True, clock=lambda: WALL)
    join = session.join_datagram()
    session.accept_welcome(WelcomePdu(
        nonce=session.nonce, session_token=b"k" * 16, site=2, application=1, avatar=ME,
        group_plan=GroupPlan(25.0, "239.255.1.0/24", 256, 3000), world_hash="",
        world_url="tcp://h:1", simulation_time=0.0, heartbeat_interval=1.0, timeout=3.0), 0.0)
    return session, join


def test_with_timestamp_changes_only_the_header_timestamp() -> None:
    data = chat_pdu(ME, "hi").encode()
    stamped = with_timestamp(data, 0x80000001)
    assert stamped[4:8] == bytes.fromhex("80000001")
    assert stamped[:4] + stamped[8:] == data[:4] + data[8:]


def test_a_client_stamps_everything_it_sends_with_its_wall_clock() -> None:
    session, join = _joined_session()
    sealed = session.seal([pdu.encode() for pdu in (
        chat_pdu(ME, "hello"),
        TransferOwnershipPdu(transfer_type=TransferRole.REQUEST, transfer_entity_id=ME),
        AvatarControlPdu(entity_id=ME, velocity=(0.0, 0.0, 0.0), yaw_rate=0.0))])
    datagrams = [join, sealed, session.heartbeat_datagram(1.0), session.leave_datagram("bye")]
    stamps = {type(pdu).__name__: pdu.header.timestamp
              for datagram in datagrams for pdu in decode_datagram(datagram)
              if not isinstance(pdu, AuthTrailerPdu)}  # the trailer is appended, unstamped
    assert set(stamps) == {"JoinPdu", "SignalPdu", "TransferOwnershipPdu", "AvatarControlPdu",
                           "HeartbeatPdu", "LeavePdu"}
    assert set(stamps.values()) == {STAMP}


def test_the_server_restamps_relayed_chat_with_its_simulation_time() -> None:
    loaded, world_hash = load_server_world(None)
    server = Server(ServerSettings(), loaded, world_hash)
    welcome = server.clients.join(1, "t", ("127.0.0.1", 40000), True, True, 0.0)
    session = server.sessions.get(welcome.session_token)
    server.world.time = 754.5
    said = chat_pdu(welcome.avatar, "hello")  # timestamp 0, as a foreign client may send
    assert said.header.timestamp == 0 and server.clients.chat(session, said)
    relayed = [decode(part) for datagram in server.take_pending().events
               for part in unbundle(datagram)]
    signal = next(pdu for pdu in relayed if isinstance(pdu, SignalPdu))
    assert signal.header.timestamp == dis_timestamp(754.5, absolute=False) != 0
    assert signal.data == said.data and signal.entity_id == said.entity_id

"""UDP multicast transport, exercised with real sockets inside a private network namespace.

Every group is in 239.255.0.0/16 and every TTL is 0; the namespace holds only ``lo``,
so nothing sent here can reach another host. Every wait is bounded.
"""

from __future__ import annotations

import asyncio
import errno
import ipaddress
import os
import socket
import time

import pytest

from dve.protocol.bundle import bundle, unbundle
from dve.protocol.header import DIS_VERSION, HEADER, HEADER_SIZE, PduType, ProtocolFamily
from dve.protocol.transport import (
    DIS_PORT,
    LOCAL_SCOPE,
    MulticastConfig,
    MulticastReceiver,
    MulticastSender,
    TransportError,
    UdpEndpoint,
    check_group,
    new_event_loop,
)

from netns import NetNamespace, entered

RECV_TIMEOUT_S = 2.0
#: How long "nothing arrives" is watched for; loopback delivery takes microseconds.
SILENCE_S = 0.3

GROUP_A = "239.255.0.1"
GROUP_B = "239.255.0.2"


def make_pdu(pdu_type: int, length: int, seq: int) -> bytes:
    """A well-formed DIS 7 PDU: a 12-byte header whose length field is ``length``."""
    body = bytes((seq * 7 + i) % 256 for i in range(length - HEADER_SIZE))
    header = HEADER.pack(
        DIS_VERSION, 1, pdu_type, ProtocolFamily.ENTITY_INFORMATION, seq << 1 | 1, length, 0, 0
    )
    return header + body


async def recv(rx: MulticastReceiver | UdpEndpoint) -> tuple[bytes, tuple[str, int]]:
    return await asyncio.wait_for(rx.recv(), RECV_TIMEOUT_S)


async def assert_silent(rx: MulticastReceiver | UdpEndpoint) -> None:
    with pytest.raises(TimeoutError):
        await asyncio.wait_for(rx.recv(), SILENCE_S)


def netns_inode(path: str = "/proc/thread-self/ns/net") -> int:
    return os.stat(path).st_ino


# --- the namespace itself -------------------------------------------------------------


def test_namespace_is_private(netns: NetNamespace) -> None:
    assert netns_inode() == netns_inode(netns.path)
    assert [name for _, name in socket.if_nameindex()] == ["lo"]
    listed = netns.run(["ip", "-o", "link", "show"])
    assert listed.returncode == 0, listed.stderr
    assert [line.split(":")[1].strip() for line in listed.stdout.splitlines()] == ["lo"]


def test_entering_and_leaving_restores_the_thread(netns_outside: NetNamespace) -> None:
    before = netns_inode()
    assert before != netns_inode(netns_outside.path)
    with entered(netns_outside):
        assert netns_inode() == netns_inode(netns_outside.path)
    assert netns_inode() == before


def test_packet_loss_helper(netns: NetNamespace) -> None:
    netns.set_loss(100.0)  # skips where sch_netem is unavailable

    async def exchange() -> None:
        async with await MulticastReceiver.open() as rx, await MulticastSender.open() as tx:
            await tx.send([make_pdu(PduType.ENTITY_STATE, 144, 1)])
            await assert_silent(rx)
            netns.clear_loss()
            await tx.send([make_pdu(PduType.ENTITY_STATE, 144, 2)])
            await recv(rx)

    asyncio.run(exchange())


# --- multicast ------------------------------------------------------------------------


async def test_bundled_pdus_round_trip(netns: NetNamespace) -> None:
    pdus = [make_pdu(PduType.ENTITY_STATE, 144, seq) for seq in range(12)]
    pdus += [make_pdu(PduType.REMOVE_ENTITY, 28, 100), make_pdu(PduType.SIGNAL, HEADER_SIZE, 101)]
    datagrams = bundle(pdus, max_size=600)
    assert len(datagrams) > 1

    assert netns_inode() == netns_inode(netns.path)  # the event loop's thread is inside
    async with await MulticastReceiver.open() as rx, await MulticastSender.open() as tx:
        assert rx.config.port == DIS_PORT
        assert await tx.send(datagrams) == len(datagrams)
        received: list[bytes] = []
        for expected in datagrams:
            data, source = await recv(rx)
            assert data == expected
            assert source == tx.local_address
            received += [bytes(part) for part in unbundle(data)]
    assert received == pdus


async def test_kernel_stamps_time_the_arrival_not_the_read(netns: NetNamespace) -> None:
    """A reader busy elsewhere reads a datagram late; with kernel stamps its arrival time
    is when the socket got it (the load test's latency), without them when it was read."""
    async with (
        await MulticastReceiver.open(kernel_stamps=True) as stamped,
        await MulticastReceiver.open() as plain,
        await MulticastSender.open() as tx,
    ):
        for seq in range(3):  # the first stamp request turns stamping on
            sent = time.monotonic()
            await tx.send([make_pdu(PduType.ENTITY_STATE, 144, seq)])
            time.sleep(0.05)  # busy: the loop cannot read meanwhile
            _, _, arrived = await asyncio.wait_for(stamped.recv_stamped(), 2.0)
            _, _, read = await asyncio.wait_for(plain.recv_stamped(), 2.0)
        assert sent <= arrived < sent + 0.02
        assert read >= sent + 0.05


async def test_join_and_leave_change_what_arrives(netns: NetNamespace) -> None:
    pdu = make_pdu(PduType.ENTITY_STATE, 144, 1)
    async with (
        await MulticastReceiver.open(groups=[]) as rx,
        await MulticastSender.open() as tx,
    ):
        await tx.send([pdu], GROUP_A)
        await assert_silent(rx)

        assert rx.join(GROUP_A) is True
        assert rx.join(GROUP_A) is False  # joining twice is a no-op
        assert rx.groups == {GROUP_A}
        await tx.send([pdu], GROUP_A)
        assert (await recv(rx))[0] == pdu

        assert rx.leave(GROUP_A) is True
        assert rx.leave(GROUP_A) is False  # leaving an unjoined group is a no-op
        assert rx.leave(GROUP_B) is False
        assert rx.groups == set()
        await tx.send([pdu], GROUP_A)
        await assert_silent(rx)

        rx.join(GROUP_A)
        await tx.send([pdu], GROUP_A)
        assert (await recv(rx))[0] == pdu


async def test_two_groups_on_one_port_reach_only_their_members(netns: NetNamespace) -> None:
    to_a, to_b = make_pdu(PduType.ENTITY_STATE, 144, 1), make_pdu(PduType.ENTITY_STATE, 144, 2)
    async with (
        await MulticastReceiver.open(groups=[GROUP_A]) as rx_a,
        await MulticastReceiver.open(groups=[GROUP_B]) as rx_b,
        await MulticastReceiver.open(groups=[GROUP_A, GROUP_B]) as rx_both,
        await MulticastSender.open() as tx,
    ):
        assert rx_a.local_address[1] == rx_b.local_address[1] == DIS_PORT
        await tx.send([to_a], GROUP_A)
        await tx.send([to_b], GROUP_B)
        assert (await recv(rx_a))[0] == to_a
        assert (await recv(rx_b))[0] == to_b
        assert [(await recv(rx_both))[0] for _ in range(2)] == [to_a, to_b]
        await assert_silent(rx_a)
        await assert_silent(rx_b)


@pytest.mark.parametrize("loopback", [True, False])
async def test_sender_socket_options(netns: NetNamespace, loopback: bool) -> None:
    # Only the options: on ``lo`` itself the device loops every datagram back, so
    # IP_MULTICAST_LOOP=0 cannot silence receivers there (Linux uses ip_output, not
    # ip_mc_output, for multicast routed out of a loopback device).
    async with await MulticastSender.open(MulticastConfig(loopback=loopback)) as tx:
        sock = tx._sock
        assert sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 0
        assert sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP) == int(loopback)
        assert tx.local_address[0] == "127.0.0.1"


async def test_slow_reader_loses_the_oldest_datagrams(netns: NetNamespace) -> None:
    pdus = [make_pdu(PduType.ENTITY_STATE, 144, seq) for seq in range(5)]
    async with (
        await MulticastReceiver.open(queue_limit=2) as rx,
        await MulticastSender.open() as tx,
    ):
        await tx.send(pdus)

        async def until_dropped() -> None:
            while rx.dropped < 3:
                await asyncio.sleep(0.01)

        await asyncio.wait_for(until_dropped(), RECV_TIMEOUT_S)
        assert [(await recv(rx))[0] for _ in range(2)] == pdus[3:]


def test_works_on_uvloop(netns: NetNamespace) -> None:
    pytest.importorskip("uvloop")
    pdu = make_pdu(PduType.ENTITY_STATE, 144, 1)

    async def exchange() -> bytes:
        assert type(asyncio.get_running_loop()).__module__.startswith("uvloop")
        rx = await MulticastReceiver.open(groups=[])
        async with rx, await MulticastSender.open() as tx:
            rx.join(GROUP_B)
            await tx.send([pdu], GROUP_B)
            data = (await recv(rx))[0]
            rx.leave(GROUP_B)
            await tx.send([pdu], GROUP_B)
            await assert_silent(rx)
            return data

    with asyncio.Runner(loop_factory=new_event_loop) as runner:
        assert runner.run(exchange()) == pdu


# --- unicast --------------------------------------------------------------------------


async def test_unicast_request_and_reply(netns: NetNamespace) -> None:
    async with await UdpEndpoint.open(DIS_PORT) as server, await UdpEndpoint.open() as client:
        assert server.local_address == ("127.0.0.1", DIS_PORT)
        request, reply = make_pdu(PduType.DATA, 40, 1), make_pdu(PduType.ACKNOWLEDGE, 32, 2)
        await client.send([request], server.local_address)
        data, source = await recv(server)
        assert (data, source) == (request, client.local_address)
        await server.send([reply], source)
        assert await recv(client) == (reply, server.local_address)


# --- errors ---------------------------------------------------------------------------


async def test_os_errors_become_transport_errors_naming_the_address(netns: NetNamespace) -> None:
    async with await UdpEndpoint.open() as taken:
        port = taken.local_address[1]
        with pytest.raises(TransportError, match=f"127.0.0.1:{port}") as caught:
            await UdpEndpoint.open(port)
        assert caught.value.errno == errno.EADDRINUSE
        assert isinstance(caught.value, OSError)

    # 192.0.2.1 (TEST-NET-1) is no interface of the namespace.
    async with await MulticastReceiver.open(groups=[]) as rx:
        with pytest.raises(TransportError, match=r"239\.255\.0\.2.*192\.0\.2\.1"):
            rx.join(GROUP_B, "192.0.2.1")
        assert rx.groups == set()

    rx = await MulticastReceiver.open()
    await rx.aclose()
    with pytest.raises(TransportError, match="closed"):
        await rx.recv()


async def test_send_takes_a_list(netns: NetNamespace) -> None:
    async with await MulticastSender.open() as tx:
        with pytest.raises(TypeError):
            await tx.send(make_pdu(PduType.ENTITY_STATE, 144, 1))
        with pytest.raises(ValueError):
            await tx.send([b""])
        with pytest.raises(ValueError, match="multicast"):
            await tx.send([b"x"], "127.0.0.1")


async def test_unicast_refuses_multicast_destinations(netns: NetNamespace) -> None:
    # A plain socket would multicast with TTL 1; multicast goes through MulticastSender.
    async with await UdpEndpoint.open() as endpoint:
        with pytest.raises(ValueError, match="multicast"):
            await endpoint.send([b"x"], (GROUP_A, DIS_PORT))


# --- configuration (no sockets) -------------------------------------------------------


def test_config_defaults_are_local() -> None:
    config = MulticastConfig()
    assert (config.group, config.port, config.interface) == ("239.255.0.1", 3000, "127.0.0.1")
    assert config.ttl == 0 and config.loopback and config.reuse_port
    assert config.recv_buffer > 0
    assert ipaddress.IPv4Address(check_group(config.group)) in LOCAL_SCOPE


@pytest.mark.parametrize("group", ["10.0.0.1", "127.0.0.1", "255.255.255.255", "ff02::1", "x"])
def test_config_refuses_non_multicast_groups(group: str) -> None:
    with pytest.raises(ValueError, match="group"):
        MulticastConfig(group=group)


def test_config_refuses_ttl_above_zero_unless_allowed() -> None:
    with pytest.raises(ValueError, match="allow_ttl"):
        MulticastConfig(ttl=1)
    assert MulticastConfig(ttl=1, allow_ttl=True).ttl == 1
    with pytest.raises(ValueError):
        MulticastConfig(ttl=256, allow_ttl=True)


@pytest.mark.parametrize(
    "changes",
    [
        {"port": -1},
        {"port": 65536},
        {"interface": "239.255.0.9"},
        {"interface": "lo"},
        {"recv_buffer": 0},
        {"ttl": True},
    ],
)
def test_config_refuses_bad_values(changes: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        MulticastConfig(**changes)  # type: ignore[arg-type]


def test_config_is_frozen() -> None:
    config = MulticastConfig(group="239.255.0.7")
    with pytest.raises(AttributeError):
        config.port = 1  # type: ignore[misc]

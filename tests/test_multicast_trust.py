"""Trust in multicast (issue #24, item 9), against the real server and real clients in a
private namespace: forged Entity State, Remove Entity, EventSequence and Stop/Freeze on the
groups, sent from a foreign socket and, with a raw socket, from the server's own address
(the spoofer's best shot). With a secret only what the group key seals counts; without one
the address and sequence-window checks still hold. Every flood is bounded in count and
time."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import numpy as np
import pytest

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.remote import entity_key
from dve.client.sessions.replay_cli import ReplayOptions
from dve.client.sessions.replay_schedule import Replayer
from dve.protocol.auth import sign
from dve.protocol.batch import EntityStateBatch, encode_entity_states
from dve.protocol.codec import decode_datagram
from dve.protocol.event_datagram import event_datagram
from dve.protocol.extension import EventSequencePdu, StatusReportPdu, StatusRequestPdu
from dve.protocol.group_auth import GroupKey, GroupSealer, GroupVerifier, strip_trailer
from dve.protocol.pdus import RemoveEntityPdu, SignalPdu, StopFreezePdu
from dve.protocol.records import EntityId
from dve.protocol.transport import (
    MulticastConfig,
    MulticastReceiver,
    MulticastSender,
    UdpEndpoint,
    open_receive_socket,
)
from dve.sim.physics.worldfile import load_default_world

from netns import NetNamespace
from test_server_support import CONTROL, SESSION_GROUP, ServerProcess, run_server
from waiting import eventually

pytestmark = pytest.mark.netns
SECRET = "correct horse battery"
ROTATION_S = "4"  # short, so the tests run across key rotations
WAIT_S = 10.0
FLOOD = 2000


# --------------------------------------------------------------------------- helpers


def _udp_packet(source: tuple[str, int], target: tuple[str, int], payload: bytes) -> bytes:
    """An IPv4 + UDP packet with any source address (the kernel fills the IP checksum; a
    zero UDP checksum means none)."""
    udp = struct.pack("!HHHH", source[1], target[1], 8 + len(payload), 0)
    ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 28 + len(payload), 0, 0, 1, socket.IPPROTO_UDP,
                     0, socket.inet_aton(source[0]), socket.inet_aton(target[0]))
    return ip + udp + payload


class Spoofer:
    """Sends datagrams that claim to come from any address (a raw socket, as root may)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)

    def send(self, source: tuple[str, int], target: tuple[str, int], payload: bytes) -> None:
        self.sock.sendto(_udp_packet(source, target, payload), (target[0], 0))

    def close(self) -> None:
        self.sock.close()


def _source(client: Client) -> tuple[str, int]:
    host, _, port = client.welcome.event_source.rpartition(":")
    return host, int(port)


def _config(name: str, secret: bool, **changes: object) -> ClientConfig:
    return ClientConfig(name=name, secret=SECRET.encode() if secret else None,
                        join_timeout=20.0, **changes)


def _crate_key() -> int:
    world = load_default_world().world
    row = world.row(load_default_world().bodies["crate-00"])
    return entity_key((1, 1, int(world.id[row]) + 1))


def _forged_state(key: int, where: tuple[float, float, float]) -> bytes:
    batch = EntityStateBatch.zeros(1)
    batch.entity_id[0] = (key >> 32, (key >> 16) & 0xFFFF, key & 0xFFFF)
    batch.location[0] = where
    return encode_entity_states(batch)


def _event(sequence: int, pdu: object) -> bytes:
    return event_datagram(pdu.encode(), EventSequencePdu(channel=0, sequence=sequence))


def _position(client: Client, key: int) -> np.ndarray | None:
    frame = client.frame()
    row = frame.find(key)
    return None if row < 0 else frame.position[row].copy()


async def _clients_on_server(secret: bool) -> float:
    request = StatusRequestPdu(nonce=5).encode()
    if secret:
        request = sign(request, b"", 0, SECRET.encode())
    async with await UdpEndpoint.open(0) as endpoint:
        await endpoint.send([request], CONTROL)
        data, _ = await asyncio.wait_for(endpoint.recv(), 3.0)
    (report,) = [p for p in decode_datagram(data) if isinstance(p, StatusReportPdu)]
    return report.stats["clients"]


@contextlib.contextmanager
def _server(netns: NetNamespace, secret: bool) -> Iterator[ServerProcess]:
    args = ("--secret", SECRET) if secret else ()
    with run_server(netns, "--tick-hz", "30", *args,
                    env={"DVE_GROUP_KEY_ROTATION": ROTATION_S}) as server:
        yield server


@contextlib.asynccontextmanager
async def _joined(*clients: Client) -> AsyncIterator[tuple[Client, ...]]:
    try:
        for client in clients:
            await client.start()
        yield clients
    finally:
        for client in clients:
            await client.close()


# --------------------------------------------------------------------------- forgeries


async def test_with_a_secret_forged_state_and_remove_change_nothing(netns) -> None:
    crate = _crate_key()
    spoofer = Spoofer()
    with _server(netns, secret=True):
        async with _joined(Client(_config("watcher", True)),
                           Client(_config("walker", True, wants_avatar=True))) as (
                watcher, walker), await MulticastSender.open() as foreign:
            await eventually(lambda: _position(watcher, crate) is not None, WAIT_S, "the crate")
            await eventually(lambda: _position(watcher, walker.avatar_key) is not None, WAIT_S,
                             "the walker's avatar")
            before = _position(watcher, crate)
            source = _source(watcher)
            groups = sorted(watcher._groups.joined)
            state = _forged_state(crate, (500.0, 500.0, 10.0))
            wrong_key = GroupSealer(GroupKey(watcher.welcome.group_key_id, bytes(32)))
            # a real sealed datagram, captured, to replay
            capture = await MulticastReceiver.open(MulticastConfig(), [g for g, _ in groups])
            real, _ = await asyncio.wait_for(capture.recv(), 5.0)
            await capture.aclose()
            released = watcher.recovery.channels[0].released
            remove = _event(released + 1, RemoveEntityPdu(
                originating_id=EntityId(1, 1, 0), receiving_id=walker.welcome.avatar))
            for _ in range(3):
                for group, port in groups:
                    for forged in (state, wrong_key.seal(state, 10**9)):
                        await foreign.send([forged], group)
                        spoofer.send(source, (group, port), forged)
                    spoofer.send(source, (group, port), real)  # a replay
                for forged in (remove, wrong_key.seal(remove, 10**9 + 1)):
                    await foreign.send([forged], SESSION_GROUP)
                    spoofer.send(source, (SESSION_GROUP, 3000), forged)
                await asyncio.sleep(0.2)
            drops = watcher.reader.drops
            await eventually(lambda: drops["group_replay"] > 0, WAIT_S, "the replay refused")
            assert drops["foreign_multicast"] >= 3 * (2 * len(groups) + 2)
            assert drops["group_missing_trailer"] >= 3 * (len(groups) + 1)
            assert drops["group_bad_mac"] >= 3 * (len(groups) + 1)
            after = _position(watcher, crate)
            assert after is not None and np.linalg.norm(after - before) < 1.0
            assert _position(watcher, walker.avatar_key) is not None  # not removed
            assert watcher.failure is None and walker.failure is None
    spoofer.close()


@pytest.mark.parametrize("secret", [True, False], ids=["secret", "no-secret"])
async def test_a_forged_event_sequence_does_not_drop_the_real_event(netns, secret) -> None:
    """The forger takes the next sequence number (and, without a secret, one far ahead
    from the server's own address): the real event still arrives, nothing is Nacked."""
    spoofer = Spoofer()
    with _server(netns, secret):
        async with _joined(Client(_config("listener", secret)),
                           Client(_config("speaker", secret, wants_avatar=True))) as (
                listener, speaker), await MulticastSender.open() as foreign:
            heard: list[bytes] = []
            listener.listeners.append(
                lambda pdu: heard.append(pdu.data) if isinstance(pdu, SignalPdu) else None)
            await eventually(lambda: listener.recovery.channels.get(0) is not None
                             and listener.recovery.channels[0].released is not None,
                             WAIT_S, "the late join")
            await asyncio.sleep(0.5)
            released = listener.recovery.channels[0].released
            fake = SignalPdu(entity_id=speaker.welcome.avatar, encoding_scheme=0x4000,
                             tdl_type=0, sample_rate=0, samples=0, data=b"forged")
            source = _source(listener)
            nacks = listener.recovery.nacks_sent()
            for offset in (1, 2, 3):
                await foreign.send([_event(released + offset, fake)], SESSION_GROUP)
            far = _event(released + 10**6, fake)
            spoofer.send(source, (SESSION_GROUP, 3000), far)
            await asyncio.sleep(0.3)
            await speaker.say("real")
            await eventually(lambda: b"real" in heard, WAIT_S, "the real chat line")
            assert b"forged" not in heard
            assert listener.reader.drops["foreign_multicast"] >= 3
            if secret:
                assert listener.reader.drops["group_missing_trailer"] >= 1
            else:  # the fabric is trusted, but the window is not: counted, not Nacked
                assert listener.recovery.out_of_window() >= 1
            assert listener.recovery.nacks_sent() == nacks and not listener.recovery.held()
    spoofer.close()


def _cli_client(ns: NetNamespace, log: Path, secret: bool, *args: str) -> subprocess.Popen:
    extra = ("--secret", SECRET) if secret else ()
    handle = log.open("ab")
    return ns.popen([sys.executable, "-m", "dve", "client", "--quiet", "--join-timeout", "30",
                     *extra, *args], stdout=handle, stderr=subprocess.STDOUT)


@pytest.mark.parametrize("secret", [True, False], ids=["secret", "no-secret"])
async def test_a_stop_freeze_flood_ends_no_client_and_leaves_no_zombie(netns, tmp_path,
                                                                         secret) -> None:
    """2,000 forged Stop/Freeze: unicast to the clients' control ports and multicast on the
    session group from another address, and from the server's own address on the group.
    Without a secret the last kind is believed (a trusted fabric), so the clients rejoin,
    naming their old session: the server ends it at once, no zombie is left."""
    spoofer = Spoofer()
    with _server(netns, secret):
        bot = _cli_client(netns, tmp_path / "bot.log", secret, "--avatar", "--bot", "wander",
                          "--name", "bot")
        observer_process = _cli_client(netns, tmp_path / "observer.log", secret, "--name", "obs")
        try:
            async with _joined(Client(_config("watcher", secret)),
                               Client(_config("walker", secret, wants_avatar=True))) as clients, \
                    await UdpEndpoint.open(0) as foreign_unicast, \
                    await MulticastSender.open() as foreign:
                deadline = time.monotonic() + 30.0
                while await _clients_on_server(secret) < 4:
                    assert time.monotonic() < deadline, "the CLI clients did not join"
                    await asyncio.sleep(0.5)
                source = _source(clients[0])
                stop = StopFreezePdu(originating_id=EntityId(1, 1, 0),
                                     receiving_id=EntityId(0xFFFF, 0xFFFF, 0xFFFF), reason=2,
                                     frozen_behavior=0, request_id=0).encode()
                sequenced = [_event(s, StopFreezePdu(reason=2)) for s in (10**6, 1, 2)]
                started = time.monotonic()
                for i in range(FLOOD // 4):
                    for client in clients:
                        await foreign_unicast.send([stop], client._control.local_address)
                    await foreign.send([stop, sequenced[i % 3]], SESSION_GROUP)
                    spoofer.send(source, (SESSION_GROUP, 3000), stop)
                    if i % 50 == 49:
                        await asyncio.sleep(0.01)
                assert time.monotonic() - started < 20.0
                for client in clients:
                    await eventually(lambda c=client: c.session.joined, WAIT_S, "rejoined")
                    assert client.failure is None
                    if secret:
                        assert client.stats.rejoins == 0
                        assert client.reader.drops["group_missing_trailer"] > 0
                    else:  # the spoofed ones were believed: rejoins, each ending the old one
                        assert client.stats.rejoins > 0
                    assert client.reader.drops["foreign_multicast"] > 0
                assert bot.poll() is None and observer_process.poll() is None
                deadline = time.monotonic() + 15.0
                while (count := await _clients_on_server(secret)) != 4:
                    assert time.monotonic() < deadline, f"{count} sessions, not 4: zombies"
                    await asyncio.sleep(0.5)
        finally:
            for process in (bot, observer_process):
                process.terminate()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    process.wait(10)
                if process.poll() is None:
                    process.kill()
    spoofer.close()


# --------------------------------------------------------------------------- sockets, keys


async def test_with_a_secret_every_multicast_datagram_is_sealed_within_1400_bytes(
        netns) -> None:
    with _server(netns, secret=True):
        async with _joined(Client(_config("watcher", True))) as (watcher,):
            groups = [g for g, _ in sorted(watcher._groups.joined)]
            async with await MulticastReceiver.open(MulticastConfig(), groups) as tap, \
                    _joined(Client(_config("walker", True, wants_avatar=True))):
                got = []
                until = time.monotonic() + 6.0  # past a DR heartbeat: full bundles
                while time.monotonic() < until and len(got) < 2000:
                    with contextlib.suppress(TimeoutError):
                        got.append(await asyncio.wait_for(tap.recv(), 1.0))
                check = GroupVerifier(watcher.session.trust.verifier.ring)  # while joined
            bodies = [check.open(data, "all groups") for data, _ in got]  # one counter
            assert all(len(data) <= 1400 for data, _ in got)
            assert max(len(data) for data, _ in got) > 1300  # full bundles: 9 PDUs + trailer
            assert {sender for _, sender in got} == {_source(watcher)}
            assert any(isinstance(p, EventSequencePdu) for b in bodies
                       for p in decode_datagram(b))


async def test_unicast_to_the_group_port_never_reaches_a_group_socket(netns) -> None:
    config = MulticastConfig(port=3300)
    async with await MulticastReceiver.open(config, bind_group=True) as bound, \
            await MulticastReceiver.open(config) as wildcard, \
            await UdpEndpoint.open(0) as stranger, \
            await MulticastSender.open(MulticastConfig(port=3300)) as sender:
        with pytest.raises(ValueError):
            bound.join("239.255.0.2")  # bound to its group: no other one
        await stranger.send([b"unicast"], ("127.0.0.1", 3300))
        data, _ = await asyncio.wait_for(wildcard.recv(), 2.0)  # what used to reach clients
        assert data == b"unicast"
        await sender.send([b"multicast"])
        data, _ = await asyncio.wait_for(bound.recv(), 2.0)
        assert data == b"multicast"  # the unicast never arrived before it
    sock = open_receive_socket(config, bind_group=True)
    assert sock.getsockname() == (config.group, 3300)
    sock.close()


async def test_a_client_hears_nothing_unicast_on_its_group_port(netns) -> None:
    with _server(netns, secret=False):
        async with _joined(Client(_config("watcher", False))) as (watcher,), \
                await UdpEndpoint.open(0) as stranger:
            await asyncio.sleep(0.5)
            before = sum(watcher.reader.drops.values())
            state = _forged_state(_crate_key(), (500.0, 500.0, 10.0))
            for _ in range(200):
                await stranger.send([state, b"garbage"], ("127.0.0.1", 3000))
            await asyncio.sleep(0.5)
            assert sum(watcher.reader.drops.values()) == before  # never even seen
            assert all(r.bound_group for r in watcher._groups.receivers)


async def test_group_key_rotation_keeps_the_client_receiving(netns) -> None:
    """Rotation every 4 s: three new keys (within 20 s, so a slow heartbeat echo on a
    loaded machine does not end the watch early), and Entity State keeps arriving."""
    with _server(netns, secret=True):
        async with _joined(Client(_config("watcher", True)),
                           Client(_config("walker", True, wants_avatar=True))) as (
                watcher, walker):
            first = watcher.session.trust.newest_key
            counts = []
            for _ in range(20):
                if len(counts) >= 14 and watcher.session.trust.newest_key >= first + 3:
                    break
                await walker.control_avatar((1.0, 0.0, 0.0))
                before = watcher.stats.pdus_total
                await asyncio.sleep(1.0)
                counts.append(watcher.stats.pdus_total - before)
            assert watcher.session.trust.newest_key >= first + 3
            assert min(counts) > 0, counts  # no second without news
            drops = watcher.reader.drops
            assert drops["group_unknown_key"] == 0 and drops["group_bad_mac"] == 0
            assert watcher.failure is None


async def test_a_stop_freeze_during_the_late_join_does_not_end_the_start(netns) -> None:
    """The race behind the exits: Stop/Freeze while ``start`` waits for the late join
    cancelled the very task ``start`` awaited. Now ``start`` waits for the rejoin."""
    from client_fake_server import FakeServer

    fake = await FakeServer.start()
    try:
        fake.hold_snapshot.clear()  # the late join stalls on the snapshot
        client = Client(ClientConfig(control_port=fake.control_port, join_timeout=5.0))
        starting = asyncio.create_task(client.start())
        await eventually(lambda: fake.snapshot_requests == 1, WAIT_S, "the snapshot request")
        first = client.welcome.session_token
        await fake.announce(StopFreezePdu(reason=2))  # from the fake's own event source
        await eventually(lambda: client.stats.rejoins == 1, WAIT_S, "the rejoin")
        fake.hold_snapshot.set()
        welcome = await asyncio.wait_for(starting, WAIT_S)
        assert welcome.session_token != first and client.failure is None
        assert client.session.joined
        await client.close()
    finally:
        await fake.close(stop_freeze=False)


async def test_a_sealed_recording_replays_without_its_trailers(netns, tmp_path) -> None:
    """The recorder keeps the live trailers; the replayer cuts them off (they would not
    verify) and serves a Welcome without a group key, so its clients verify nothing and
    still see the world and its events."""
    path = tmp_path / "sealed.dvr"
    with _server(netns, secret=True):
        async with _joined(Client(_config("walker", True, wants_avatar=True))) as (walker,):
            recorder = netns.popen([sys.executable, "-m", "dve", "record", "-o", str(path),
                                    "--duration", "4", "--secret", SECRET],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
            await asyncio.sleep(1.5)
            for _ in range(20):
                await walker.control_avatar((2.0, 0.0, 0.0))
                await asyncio.sleep(0.1)
            assert await asyncio.to_thread(recorder.wait, 30) == 0
    replayer = Replayer(path, ReplayOptions(speed=1.0))
    task = asyncio.create_task(replayer.run())
    try:
        await asyncio.sleep(0.5)
        async with _joined(Client(_config("late", False))) as (late,), \
                await MulticastReceiver.open(MulticastConfig(), [SESSION_GROUP, *(
                    g for g, _ in late._groups.joined)]) as tap:
            assert late.welcome.group_key == b"" and late.session.trust.verifier is None
            data, _ = await asyncio.wait_for(tap.recv(), 5.0)
            assert strip_trailer(data) == data  # what the replay sends carries none
            await eventually(lambda: len(late.frame()) > 40, WAIT_S, "the replayed world")
            assert not any(reason.startswith("group_") for reason in late.reader.drops)
            assert late.reader.drops["foreign_multicast"] == 0
    finally:
        replayer.stop()
        await asyncio.wait_for(task, 10.0)

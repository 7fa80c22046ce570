"""The client library and ``dve client`` against the real ``dve server``, in a namespace.

The server runs as a subprocess inside the test's private network namespace; every wait
is bounded and every process is stopped by the test.
"""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
from collections.abc import Iterator
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.errors import ServerTimeout
from dve.client.remote import SERVER_OWNED, entity_key, key_to_id
from dve.protocol.pdus import AcknowledgePdu, CreateEntityPdu, RemoveEntityPdu
from dve.sim.physics.worldfile import load_default_world

from netns import NetNamespace
from waiting import eventually as wait_until

pytestmark = pytest.mark.netns
START_S = 40.0  # a cold server imports numpy, trimesh, the sim: seconds, more on a loaded machine
WAIT_S = 8.0


eventually = partial(wait_until, timeout=WAIT_S)


def start_server(ns: NetNamespace, log: Path) -> subprocess.Popen:
    handle = log.open("ab")
    return ns.popen([sys.executable, "-m", "dve", "server", "--metrics-port", "0"],
                    stdout=handle, stderr=subprocess.STDOUT)


def stop(process: subprocess.Popen) -> int:
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            return process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(5)
    return process.returncode


@pytest.fixture
def server(netns: NetNamespace, tmp_path: Path) -> Iterator[subprocess.Popen]:
    process = start_server(netns, tmp_path / "server.log")
    yield process
    stop(process)


def config(**changes) -> ClientConfig:
    return ClientConfig(join_timeout=START_S, **changes)


async def test_observer_sees_avatar_join_move_and_leave(server: subprocess.Popen) -> None:
    async with Client(config(name="observer")) as observer:
        assert len(observer.frame()) == observer.stats.snapshot_entities > 0
        events: list[object] = []
        observer.listeners.append(events.append)
        walker = Client(config(name="walker", wants_avatar=True))
        await walker.start()
        try:
            avatar = walker.welcome.avatar
            key = entity_key(avatar)
            await eventually(lambda: observer.frame().find(key) >= 0, what="avatar seen")
            assert any(isinstance(e, CreateEntityPdu) and e.receiving_id == avatar
                       for e in events)
            start = observer.frame().position[observer.frame().find(key)].copy()
            for _ in range(20):
                await walker.control_avatar((2.0, 0.0, 0.0))
                await asyncio.sleep(0.05)
            await walker.control_avatar((0.0, 0.0, 0.0))
            await asyncio.sleep(0.5)
            frame, own = observer.frame(), walker.frame()
            seen = frame.position[frame.find(key)]
            assert seen[0] - start[0] > 1.0  # about 2 m/s for 1 s
            # both clients agree on where the avatar is, within the dead-reckoning threshold
            assert np.linalg.norm(seen - own.position[own.find(key)]) < 0.2
            # the Mu3D lock: the walker takes a crate; the observer learns the new owner
            acks: list[AcknowledgePdu] = []
            walker.listeners.append(
                lambda pdu: acks.append(pdu) if isinstance(pdu, AcknowledgePdu) else None)
            loaded = load_default_world()
            crate = entity_key((1, 1, int(loaded.world.id[
                loaded.world.row(loaded.bodies["crate-00"])]) + 1))
            await walker.request_ownership(key_to_id(crate))
            me = entity_key((walker.welcome.site, walker.welcome.application, 0))
            await eventually(lambda: observer.frame().owner[observer.frame().find(crate)] == me,
                             what="ownership announced")
            await eventually(lambda: bool(acks), what="Acknowledge")  # unicast, unsequenced
            assert acks[0].response_flag == 1
        finally:
            await walker.close()
        await eventually(lambda: observer.frame().find(key) < 0, what="avatar removed")
        await eventually(lambda: observer.frame().owner[observer.frame().find(crate)]
                         == SERVER_OWNED, what="ownership back to the server")
        assert any(isinstance(e, RemoveEntityPdu) and e.receiving_id == avatar for e in events)
        assert observer.reader.dropped == 0 and observer.recovery.held() == 0
        # each event once, even where recovery fetched a repeat (a loaded machine is slow to
        # answer a Nack, so it may be asked twice; the second copy is dropped)
        assert sum(isinstance(e, CreateEntityPdu) and e.receiving_id == avatar
                   for e in events) == 1


async def test_rejoin_after_server_restart(netns: NetNamespace, tmp_path: Path) -> None:
    log = tmp_path / "server.log"
    first = start_server(netns, log)
    client = Client(config(name="stayer", wants_avatar=True))
    second = None
    try:
        await client.start()
        old = client.welcome.session_token
        assert stop(first) == 0
        await eventually(lambda: not client.session.joined, what="Stop/Freeze seen")
        second = start_server(netns, log)
        await eventually(lambda: client.session.joined, timeout=START_S, what="rejoin")
        assert client.welcome.session_token != old
        await eventually(lambda: client.frame().find(client.avatar_key) >= 0, what="new avatar")
        assert client.stats.rejoins == 1 and client.failure is None
    finally:
        await client.close()
        stop(first)
        if second is not None:
            stop(second)


async def test_relay_mode_receives_by_unicast(server: subprocess.Popen) -> None:
    async with Client(config(name="relayed", wants_avatar=True, multicast="off")) as client:
        assert not client._groups.joined  # no multicast membership at all
        for _ in range(10):
            await client.control_avatar((1.0, 0.0, 0.0))
            await asyncio.sleep(0.05)
        key = client.avatar_key
        await eventually(lambda: client.frame().find(key) >= 0
                         and client.frame().age[client.frame().find(key)] < 0.5,
                         what="relayed updates of the own avatar")


async def test_relayed_observer_gets_the_groups_it_names(server: subprocess.Popen) -> None:
    # An observer has no avatar to filter by: the server relays the groups of its Interest.
    async with Client(config(name="walker", wants_avatar=True)) as walker, \
            Client(config(name="watcher", multicast="off")) as watcher:
        assert watcher.welcome.avatar is None and not watcher._groups.joined
        key = walker.avatar_key
        for _ in range(20):  # walk past the 1 m threshold: fresh Entity States must come
            await walker.control_avatar((2.0, 0.0, 0.0))
            await asyncio.sleep(0.05)

        def fresh() -> bool:
            frame = watcher.frame()
            row = frame.find(key)
            return row >= 0 and frame.age[row] < 0.5

        await eventually(fresh, what="the walker's live Entity State at the relayed observer")


def test_cli_client_headless_bot_and_log(server: subprocess.Popen, netns: NetNamespace,
                                         tmp_path: Path) -> None:
    log = tmp_path / "seen.jsonl"
    done = netns.run([sys.executable, "-m", "dve", "client", "--quiet", "--duration", "2",
                      "--bot", "circle", "--name", "circler", "--join-timeout", str(START_S),
                      "--log", str(log)], timeout=START_S + 20)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert any(line.startswith("entities=") for line in lines)
    assert lines[-1].startswith("final ") and "dropped=0" in lines[-1]
    records = [json.loads(line) for line in log.read_text().splitlines()]
    frames = [r for r in records if r["kind"] == "frame"]
    assert len(frames) >= 2
    mine = [e for e in frames[-1]["entities"] if e["marking"] == "circler"]
    assert mine, "the client's own avatar is in what it logged"


def test_cli_client_no_server_names_the_address(netns: NetNamespace) -> None:
    done = netns.run([sys.executable, "-m", "dve", "client", "--quiet", "--control-port",
                      "3999", "--join-timeout", "0.5"], timeout=20)
    assert done.returncode == 1
    assert "no Welcome from 127.0.0.1:3999 within 0.5 s" in done.stderr


def test_cli_tracker_bvh_stdin_and_haptic(server: subprocess.Popen, netns: NetNamespace
                                               ) -> None:
    bvh = Path(__file__).parent / "data" / "client_walk.bvh"
    common = ["--duration", "1.5", "--join-timeout", str(START_S)]
    done = netns.run([sys.executable, "-m", "dve", "tracker", "--source", "bvh", str(bvh),
                      *common], timeout=START_S + 20)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("joined 127.0.0.1:3001 as avatar ")
    fields = dict(item.split("=") for item in done.stdout.splitlines()[-1].split())
    assert float(fields["published"]) > 20 and float(fields["lost_reports"]) == 0
    lines = "".join(f"T 0 {2 + 0.01 * k} -6 0.9 0 0 0 1\n" for k in range(50)) + "T 0 x\n"
    done = netns.run([sys.executable, "-m", "dve", "tracker", "--source", "stdin", *common],
                     input=lines, timeout=START_S + 20)
    assert done.returncode == 0, done.stderr
    fields = dict(item.split("=") for item in done.stdout.splitlines()[-1].split())
    assert float(fields["rejected_lines"]) == 1 and float(fields["published"]) > 20
    # the hands never report and the head's last line is long past: all are lost by the end
    assert float(fields["lost_reports"]) > 0
    # dve haptic with no options: the virtual tool pushes the light crate of the default world
    done = netns.run([sys.executable, "-m", "dve", "haptic", *common], timeout=START_S + 20)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("joined 127.0.0.1:3001 as avatar ")
    assert done.stdout.splitlines()[-2].startswith("servo ")
    fields = dict(item.split("=") for item in done.stdout.splitlines()[-1].split())
    assert float(fields["published"]) > 20 and float(fields["contacts"]) > 0
    assert float(fields["peak_local_n"]) == pytest.approx(3.3)  # Touch's peak force


async def test_shared_secret_admits_only_the_right_key(netns: NetNamespace,
                                                       tmp_path: Path) -> None:
    log = (tmp_path / "server.log").open("ab")
    process = netns.popen([sys.executable, "-m", "dve", "server", "--metrics-port", "0",
                           "--secret", "s3cret-key-1"], stdout=log, stderr=subprocess.STDOUT)
    try:
        async with Client(config(name="keyed", secret=b"s3cret-key-1")) as keyed:
            await eventually(lambda: keyed.session.rtt is not None, what="heartbeat echo")
            assert len(keyed.frame()) > 0
            with pytest.raises(ServerTimeout):
                async with Client(ClientConfig(name="wrong", secret=b"wrong-key-1",
                                               join_timeout=1.0)):
                    pass
    finally:
        stop(process)

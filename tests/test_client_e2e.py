"""End to end in a private network namespace: dve server, two avatar clients with bots, a
tracker and a haptic client for 10 s. Every client sees every other's avatar where that
client itself sees it (within the dead-reckoning threshold), and nothing logs an error."""

from __future__ import annotations

import asyncio
import random
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.console.bots import Circle, Wander
from dve.client.devices.haptic import HapticSettings, run_haptic
from dve.client.devices.haptic_drivers import VirtualDevice, press_path
from dve.client.devices.haptic_main import default_target
from dve.client.devices.tracker import run_tracker
from dve.client.devices.tracker_sources import SyntheticSource

from netns import NetNamespace

pytestmark = [pytest.mark.netns, pytest.mark.slow]
RUN_S = 10.0
THRESHOLD = 1.0  # m: the server's (DIS default) dead-reckoning position threshold


async def drive(client: Client, bot, seconds: float) -> None:
    end = client.clock() + seconds
    while client.clock() < end:
        frame = client.frame()
        row = frame.find(client.avatar_key)
        if row >= 0:
            velocity, yaw_rate = bot.steer(client.clock(), frame.position[row], frame)
            await client.control_avatar(velocity, yaw_rate)
        await asyncio.sleep(0.05)


async def test_server_two_avatars_tracker_and_haptic(netns: NetNamespace,
                                                     tmp_path: Path) -> None:
    log_path = tmp_path / "server.log"
    server = netns.popen([sys.executable, "-m", "dve", "server", "--metrics-port", "0"],
                         stdout=log_path.open("ab"), stderr=subprocess.STDOUT)
    base = ClientConfig(join_timeout=40.0, snapshot_timeout=20.0, wants_avatar=True)
    clients = [Client(replace(base, name=name)) for name in ("ann", "bob", "tracked", "haptic")]
    try:
        for client in clients:
            await client.start()
        ann, bob, tracked, haptic = clients
        await asyncio.sleep(0.5)
        device = VirtualDevice(press_path(default_target(haptic)))
        worst: list[float] = []
        missing: list[str] = []

        async def watch() -> None:
            await asyncio.sleep(2.0)
            while True:
                frames = [c.frame() for c in clients]
                for viewer, frame in zip(clients, frames, strict=True):
                    for owner, own in zip(clients, frames, strict=True):
                        row, mine = frame.find(owner.avatar_key), own.find(owner.avatar_key)
                        if row < 0 or mine < 0:
                            missing.append(f"{viewer.config.name} lacks {owner.config.name}")
                            continue
                        worst.append(float(np.linalg.norm(frame.position[row]
                                                          - own.position[mine])))
                await asyncio.sleep(0.5)

        watcher = asyncio.create_task(watch())
        results = await asyncio.gather(
            drive(ann, Wander(rng=random.Random(1)), RUN_S),
            drive(bob, Circle(radius=3.0), RUN_S),
            run_tracker(tracked, SyntheticSource(radius=2.0), duration=RUN_S),
            run_haptic(haptic, device, HapticSettings(), duration=RUN_S),
        )
        watcher.cancel()
        tracker_stats, haptic_stats = results[2], results[3]
        assert not [c.relay_reason for c in clients if c.relayed]  # multicast works here
        assert not missing, missing[:5]
        assert len(worst) > 50 and max(worst) < THRESHOLD, max(worst)
        assert tracker_stats.published > 100 and haptic_stats.servo.ticks > 5000
        for client in clients:
            assert client.failure is None and client.reader.dropped == 0, client.config.name
            # recovery may have asked for and dropped a few repeats; nothing is left open
            assert client.stats.rejoins == 0 and client.recovery.held() == 0
    finally:
        for client in clients:
            await client.close()
        server.terminate()
        server.wait(10)
    logged = log_path.read_text()
    assert " error " not in logged and "Traceback" not in logged, logged[-2000:]
    # a loaded machine may slow the tick (tick_falling_behind says so); nothing else warns
    warnings = [line for line in logged.splitlines()
                if " warning " in line and "tick_falling_behind" not in line]
    assert not warnings, warnings

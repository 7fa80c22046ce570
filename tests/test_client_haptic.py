"""The haptic client: servo timing logic, local force along the surface normal, blending with
ForceFeedback, HapticState/ForceFeedback traffic with a fake server, and a tool pushing a
ball in the real server's world."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.haptic import (
    HapticLoop,
    HapticSettings,
    LocalScene,
    UnknownDevice,
    device_profile,
    run_haptic,
)
from dve.client.haptic_devices import UdpBridgeDevice, VirtualDevice, press_path
from dve.client.remote import entity_key
from dve.client.servo import ServoLoop
from dve.sim.haptics_device import Material
from dve.sim.worldfile import load_default_world

from client_fake_server import FakeServer
from netns import NetNamespace


class FakeClock:
    """Time that moves only when slept on or read (each read costs 1 µs)."""

    def __init__(self) -> None:
        self.now = 0.0

    def clock(self) -> float:
        self.now += 1e-6
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds + 50e-6  # sleep overshoots, as Linux's does


def test_servo_deadlines_are_absolute_and_late_ticks_are_skipped() -> None:
    fake = FakeClock()
    starts: list[float] = []
    loop: ServoLoop

    def tick(now: float) -> None:
        starts.append(now)
        if len(starts) == 50:
            fake.now += 0.0055  # one long stall: five and a half periods
        if len(starts) == 200:
            loop._stop.set()

    loop = ServoLoop(tick, rate=1000.0, spin=0.0002, clock=fake.clock, sleep=fake.sleep,
                     realtime=False)
    loop._run()
    periods = np.diff(starts)
    normal = np.delete(periods, 49)
    assert np.abs(normal - 1e-3).max() < 5e-6  # spin absorbs sleep's overshoot, no drift
    # the stall runs 0.5 ms past the fifth deadline after it: five ticks are let go and
    # the loop resumes on the grid (6 ms after the stalled tick), never in a burst
    assert loop.skipped == 5
    assert periods[49] == pytest.approx(6e-3, abs=5e-6)
    stats = loop.stats()
    assert stats.ticks == 200 and stats.error_max >= 0.0055 - 1e-3


def crate_scene(device: str = "omega") -> tuple[LocalScene, Material]:
    loaded = load_default_world()
    row = loaded.world.row(loaded.bodies["crate-00"])
    top = loaded.world.position[row] + [0.0, 0.0, 0.25]  # a 0.5 m crate
    material = Material(stiffness=device_profile(device).max_stiffness, damping=0.0)
    scene = LocalScene(loaded, 1, 1, tuple(top), 1.0, material, 0.05)
    return scene, material


def test_local_force_along_the_surface_normal() -> None:
    scene, material = crate_scene()
    top = (1.5, 5.0, 0.5)
    for start, direction in (((top[0], top[1], top[2] + 0.01), (0, 0, 1)),  # onto the top
                             ((1.76, 5.0, 0.25), (1, 0, 0))):  # into the +x side
        depth = 0.002  # the stroke ends 2 mm inside the surface
        path = lambda t, s=start, d=direction: tuple(  # noqa: E731
            s[i] - d[i] * min(t, 1.0) * 0.012 for i in range(3))
        device = VirtualDevice(path)
        loop = HapticLoop(device, scene, device_profile("omega"),
                          HapticSettings(device="omega", damping=0.0))
        loop.renderer.reset(np.array([start]))
        for k in range(1, 1201):
            loop.tick(k * 1e-3)
        force = np.array(loop.latest.local)
        expected = material.stiffness * depth  # 5000 N/m x 2 mm = 10 N
        assert np.linalg.norm(force) == pytest.approx(expected, rel=0.05)
        assert np.allclose(force / np.linalg.norm(force), direction, atol=1e-3)
        assert loop.latest.contact
    free = HapticLoop(VirtualDevice(lambda t: (1.5, 5.0, 1.5)), scene, device_profile("omega"),
                      HapticSettings(device="omega"))
    free.renderer.reset(np.array([[1.5, 5.0, 1.5]]))
    free.tick(0.0)
    assert free.latest.force == (0.0, 0.0, 0.0) and not free.latest.contact


def test_force_blends_fresh_feedback_and_clamps_to_the_device() -> None:
    scene, _ = crate_scene("touch")
    device = VirtualDevice(lambda t: (1.5, 5.0, 0.5 + 0.01 - min(t, 0.5) * 0.04))  # 1 cm deep
    loop = HapticLoop(device, scene, device_profile("touch"),
                      HapticSettings(device="touch", blend=0.5, feedback_timeout=0.1))
    loop.renderer.reset(np.array([[1.5, 5.0, 0.51]]))
    for k in range(1, 800):
        loop.tick(k * 1e-3)
    assert np.linalg.norm(loop.latest.force) == pytest.approx(3.3)  # Touch: 4 N asked, 3.3 peak
    loop.feedback = (0.8, (0.0, 0.0, -1.0))
    loop.tick(0.801)
    local = np.array(loop.latest.local)
    assert np.allclose(loop.latest.force, 0.5 * local + 0.5 * np.array([0, 0, -1.0]))
    loop.tick(0.95)  # the feedback went stale
    assert np.linalg.norm(loop.latest.force) == pytest.approx(3.3)
    with pytest.raises(UnknownDevice):
        device_profile("glove")


@pytest.mark.netns
async def test_haptic_state_out_and_force_feedback_in(netns: NetNamespace) -> None:
    server = await FakeServer.start()
    try:
        config = ClientConfig(control_port=server.control_port, join_timeout=2.0,
                              wants_avatar=True, name="hand")
        async with Client(config) as client:
            await server.publish_states()
            device = VirtualDevice(press_path((0.0, 0.0, 2.0)))
            published = []
            stats = await run_haptic(client, device, HapticSettings(), duration=1.0,
                                     on_publish=lambda sample, pdu: published.append(pdu))
            assert stats.published > 20 and server.haptic_states == stats.published
            assert stats.feedbacks > 10
            assert stats.servo.ticks > 100 and stats.servo.rate > 0  # the servo process ran
            assert published[-1].entity_id == client.welcome.avatar
            # free space locally: the only force commanded is the server's 1 N, blended 50 %
            commanded = np.array([pdu.commanded_force for pdu in published[-10:]])
            assert np.allclose(commanded, [0.0, 0.0, 0.5])
            heights = [pdu.tool_position[2] for pdu in published]
            assert max(heights) - min(heights) > 0.02  # the tool stroked (press path)
    finally:
        await server.close(stop_freeze=False)


@pytest.mark.netns
async def test_tool_pushes_a_ball_the_observer_sees_move(netns: NetNamespace,
                                                         tmp_path) -> None:
    # A ball, not a crate: the default world's crates weigh 75 kg on friction 0.5 (368 N to
    # slide) and the server's coupling pulls at most 40 N; a 15 kg ball rolls.
    log = (tmp_path / "server.log").open("ab")
    server = netns.popen([sys.executable, "-m", "dve", "server", "--metrics-port", "0"],
                         stdout=log, stderr=subprocess.STDOUT)
    try:
        config = ClientConfig(join_timeout=40.0, snapshot_timeout=20.0)
        async with Client(config) as observer, \
                Client(replace(config, name="hand", wants_avatar=True)) as hand:
            loaded = load_default_world()
            ball = loaded.world.row(loaded.bodies["ball-08"])
            key = entity_key((1, 1, int(loaded.world.id[ball]) + 1))
            before = observer.frame().position[observer.frame().find(key)].copy()
            x, y, z = (float(v) for v in loaded.world.position[ball])
            radius = float(loaded.world.shape_dims[ball][0])
            # from 10 cm beside the ball's -x side, 30 cm into it over 1.5 s, then hold
            device = VirtualDevice(lambda t: (x - radius - 0.1 + 0.2 * min(t, 1.5), y, z))
            stats = await run_haptic(hand, device, HapticSettings(), duration=2.5)
            await asyncio.sleep(0.5)
            frame = observer.frame()
            after = frame.position[frame.find(key)]
            assert after[0] - before[0] > 0.05, (before, after)  # pushed along +x
            assert stats.contacts > 0 and stats.peak_local_force > 0.5  # felt it locally
            assert stats.feedbacks > 0  # and the server reported the coupling's pull
    finally:
        server.terminate()
        server.wait(10)


@pytest.mark.netns
def test_udp_bridge_device(netns: NetNamespace) -> None:
    import socket

    device = UdpBridgeDevice(0)
    port = device.sock.getsockname()[1]
    bridge = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    bridge.settimeout(2.0)
    try:
        assert device.read(0.0).position == (0.0, 0.0, 0.0)  # nothing yet: rest pose
        bridge.sendto(b"P 0.1 0.2 0.3", ("127.0.0.1", port))
        bridge.sendto(b"P 0.2 0.2 0.3 0 0 0 1 10", ("127.0.0.1", port))
        bridge.sendto(b"P nan 0 0", ("127.0.0.1", port))
        deadline = time.monotonic() + 2.0
        while device.read(1.0).position != (0.2, 0.2, 0.3) and time.monotonic() < deadline:
            time.sleep(0.01)
        state = device.read(1.0)
        assert state.position == (0.2, 0.2, 0.3) and state.buttons == (True, False)
        assert device.rejected == 1
        device.write((1.0, -2.0, 0.5))
        reply, _ = bridge.recvfrom(100)
        assert reply.split() == [b"F", b"1.00000", b"-2.00000", b"0.50000"]
    finally:
        bridge.close()
        device.close()

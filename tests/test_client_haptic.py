"""The haptic client: servo timing logic, local force along the surface normal, blending with
ForceFeedback, HapticState/ForceFeedback traffic with a fake server, and the tool pushing
the default world's light crate in the real server's world."""

from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.devices.haptic import (
    HapticLoop,
    HapticSettings,
    LocalScene,
    UnknownDevice,
    device_profile,
    run_haptic,
)
from dve.client.devices.haptic_drivers import UdpBridgeDevice, VirtualDevice, press_path, push_path
from dve.client.devices.haptic_main import pick_crate
from dve.client.devices.servo import ServoLoop
from dve.client.remote import entity_key
from dve.protocol.batch import decode_entity_states
from dve.protocol.extension import HapticStatePdu
from dve.protocol.session_bodies import TOOL_RADIUS
from dve.server.app import Server, load_server_world
from dve.server.config import ServerSettings
from dve.server.haptic_tools import MAX_FORCE as COUPLING_MAX_FORCE
from dve.server.haptic_tools import PUSH_LINGER
from dve.server.pipeline import run_tick
from dve.sim.haptics.device import Material
from dve.sim.physics.worldfile import load_default_world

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


def test_a_round_tip_touches_one_radius_out() -> None:
    loaded = load_default_world()
    material = Material(stiffness=device_profile("omega").max_stiffness, damping=0.0)
    scene = LocalScene(loaded, 1, 1, (1.5, 5.0, 0.5), 1.0, material, 0.05, tip_radius=0.05)
    settings = HapticSettings(device="omega", damping=0.0)
    for height, expected in ((0.5 + 0.052, 0.0), (0.5 + 0.048, 5000.0 * 0.002)):
        loop = HapticLoop(VirtualDevice(lambda t, h=height: (1.5, 5.0, h + 0.1 * max(
            0.0, 0.5 - t))), scene, device_profile("omega"), settings)
        loop.renderer.reset(np.array([[1.5, 5.0, height + 0.05]]))
        for k in range(1, 1001):
            loop.tick(k * 1e-3)
        assert np.allclose(loop.latest.local, (0.0, 0.0, expected), atol=0.05)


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


def test_default_crate_is_the_light_one_and_the_push_path_shuttles_beside_it() -> None:
    loaded = load_default_world()
    crate = pick_crate(loaded)
    row = loaded.world.row(loaded.bodies[crate.name])
    # 40 N of coupling must slide it: friction sqrt(mu_a mu_b) m g on the concrete ground
    ground = loaded.world.row(loaded.bodies["ground"])
    mu = np.sqrt(loaded.world.friction[row] * loaded.world.friction[ground])
    assert mu * loaded.world.mass[row] * 9.81 < 0.5 * COUPLING_MAX_FORCE
    assert crate.name == "crate-haptic" and pick_crate(loaded, "crate-03").name == "crate-03"
    path = push_path(crate.centre, crate.half_extents)
    points = np.array([path(t) for t in np.linspace(0.0, 10.0, 1001)])  # one period
    x, _, z = crate.centre
    hx, hz = crate.half_extents[0], crate.half_extents[2]
    low = points[:, 2] < z  # pushing height: below the centre of mass (slides, no tipping)
    assert points[low, 0].min() < x - hx and points[low, 0].max() > x + hx
    step = np.diff(points, axis=0)
    sideways, vertical = np.abs(step[:, 0]) > 1e-9, np.abs(step[:, 2]) > 1e-9
    assert not (sideways & vertical).any()  # up, down, or along x: never diagonal
    heights = np.unique(points[1:][sideways, 2].round(6))
    assert len(heights) == 2 and heights[1] > z + hz + TOOL_RADIUS  # it goes over the box
    assert np.allclose(path(0.0), path(10.0)) and np.allclose(points[:, 1], crate.centre[1])


def test_the_server_publishes_a_pushed_crate_every_step_and_a_little_after() -> None:
    loaded, world_hash = load_server_world(None)
    server = Server(ServerSettings(), loaded, world_hash)
    welcome = server.clients.join(1, "h", ("127.0.0.1", 9), True, True, 0.0)
    session = server.sessions.get(welcome.session_token)
    crate = pick_crate(loaded)
    entity = loaded.bodies[crate.name] + 1
    for _ in range(120):  # let the crate settle and fall asleep
        run_tick(server)
    path = push_path(crate.centre, crate.half_extents)
    published, pushed = [], []
    for i in range(180):  # the first push (0 to 1.5 s), back off, lift
        t = i / 60.0
        server.haptic_state(session, HapticStatePdu(
            entity_id=welcome.avatar, tool_position=path(t), tool_orientation=(0, 0, 0, 1),
            tool_velocity=(0, 0, 0), commanded_force=(0, 0, 0), timestamp=t))
        outbox = run_tick(server)
        ids = [decode_entity_states(d).entity_id[:, 2] for _, ds, _ in outbox.multicast
               for d in ds]
        published.append(entity in np.concatenate(ids).tolist() if ids else False)
        pushed.append(bool(len(server.haptics.last_pushed)))
    moved = server.world.position[server.world.row(entity - 1)][0] - crate.centre[0]
    assert moved > 0.1  # 12 N of friction against the coupling's 40 N: it slides
    first, last = pushed.index(True), len(pushed) - pushed[::-1].index(True)
    assert all(published[first:last])  # every step from the first touch to the linger's end
    assert (last - first) / 60.0 > 0.5 + PUSH_LINGER / 2  # pushed for a while, then lingered
    assert not any(published[last + 1:])  # and then silent again: at rest, below threshold


@pytest.mark.netns
async def test_tool_pushes_a_crate_the_observer_sees_move(netns: NetNamespace,
                                                          tmp_path) -> None:
    log = (tmp_path / "server.log").open("ab")
    server = netns.popen([sys.executable, "-m", "dve", "server", "--metrics-port", "0"],
                         stdout=log, stderr=subprocess.STDOUT)
    try:
        config = ClientConfig(join_timeout=40.0, snapshot_timeout=20.0)
        async with Client(config) as observer, \
                Client(replace(config, name="hand", wants_avatar=True)) as hand:
            crate = pick_crate(load_default_world())
            key = entity_key((1, 1, load_default_world().bodies[crate.name] + 1))
            seen: list[float] = []

            def watch(sample, pdu) -> None:
                frame = observer.frame()
                seen.append(float(frame.position[frame.find(key), 0]))

            # the stroke dve haptic runs with no options: push along +x, over, push back
            device = VirtualDevice(push_path(crate.centre, crate.half_extents))
            stats = await run_haptic(hand, device, HapticSettings(), duration=7.0,
                                     on_publish=watch)
            moved = np.array(seen) - crate.centre[0]
            assert moved.max() > 0.1, moved.max()  # pushed along +x, as the observer sees it
            assert moved[-1] < moved.max() - 0.05, moved[-1]  # and back (from 5 to 6.5 s)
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

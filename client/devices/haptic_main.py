"""``dve haptic``'s main: join with an avatar, pick the device, servo and publish.

With no options the virtual device pushes the world's lightest crate to and fro (the
packaged default world has a 2 kg cardboard box at its haptic station; its 75 kg wooden
crates are more than the server's 40 N tool coupling moves), so the whole loop runs
against a local server without hardware.
"""

from __future__ import annotations

import asyncio
import sys
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.devices.haptic import HapticSample, HapticSettings, run_haptic
from dve.client.devices.haptic_drivers import (
    HapticDevice,
    UdpBridgeDevice,
    VirtualDevice,
    circle_path,
    press_path,
    push_path,
)
from dve.client.devices.haptic_keyboard import HELP, TerminalDevice
from dve.client.devices.status_lines import StatusLines, joined_line
from dve.client.errors import ClientError
from dve.client.stopping import stop_on_signals
from dve.client.terminal_input import terminal_input
from dve.protocol.transport import new_event_loop
from dve.sim.physics.shapes import ShapeType
from dve.sim.physics.worldfile import LoadedWorld

Vec3 = tuple[float, float, float]
HOVER = 0.03  # m between the surface and the tool tip where a stroke starts


class UnknownCrate(ClientError):
    """``--crate`` names no crate of the server's world (a usage error: the names are known
    only once the world is, after joining)."""


@dataclass(frozen=True)
class HapticOptions:
    config: ClientConfig
    driver: str = "virtual"
    udp_port: int = 3010
    path: str = "push"
    at: Vec3 | None = None
    crate: str | None = None
    depth: float = 0.05
    duration: float | None = None
    settings: HapticSettings = field(default_factory=HapticSettings)
    quiet: bool = False  # no status line every few seconds


@dataclass(frozen=True)
class Crate:
    """A box body of the world: where it is and its half extents."""

    name: str
    centre: Vec3
    half_extents: Vec3


def pick_crate(world: LoadedWorld, name: str | None = None) -> Crate:
    """The named crate, or the lightest (the one a hand can push through the coupling)."""
    w = world.world
    boxes = [n for n in sorted(world.bodies) if n.startswith("crate")
             and w.shape_type[w.row(world.bodies[n])] == ShapeType.BOX]
    if name is not None:
        if name not in boxes:
            known = ", ".join(boxes) if boxes else "it has none"
            raise UnknownCrate(f"no crate {name!r} in the world: {known}")
        boxes = [name]
    if not boxes:
        raise ClientError("the world has no crate: give --at X,Y,Z and --path press|circle")
    rows = w.rows(np.array([world.bodies[n] for n in boxes]))
    lightest = int(np.argmin(w.mass[rows]))  # first by name among equals
    row = rows[lightest]
    centre, half = w.position[row], w.shape_dims[row][:3]
    return Crate(boxes[lightest], (float(centre[0]), float(centre[1]), float(centre[2])),
                 (float(half[0]), float(half[1]), float(half[2])))


def default_target(client: Client, crate: str | None = None,
                   tip_radius: float = HapticSettings.tip_radius) -> Vec3:
    """Where the tool tip (of ``tip_radius``) hovers just above the lightest (or the named)
    crate's top."""
    world = client.world.loaded if client.world else None
    if world is None:
        raise ClientError("the server's world is unknown here: give --at X,Y,Z or --world")
    box = pick_crate(world, crate)
    x, y, z = box.centre
    return (x, y, z + box.half_extents[2] + tip_radius + HOVER)


def make_device(options: HapticOptions, client: Client) -> HapticDevice:
    if options.driver == "udp":
        return UdpBridgeDevice(options.udp_port, options.config.interface)
    if options.driver == "keyboard":
        return TerminalDevice(options.at or default_target(client, options.crate,
                                                           options.settings.tip_radius))
    if options.driver != "virtual":
        raise ClientError(f"unknown haptic driver {options.driver!r}: virtual, keyboard or udp")
    if options.path == "push":
        if options.at is not None:
            raise ClientError("--at starts a press or circle stroke; push picks a crate")
        world = client.world.loaded if client.world else None
        if world is None:
            raise ClientError("the server's world is unknown here: give --world")
        box = pick_crate(world, options.crate)
        return VirtualDevice(push_path(box.centre, box.half_extents))
    target = options.at or default_target(client, options.crate, options.settings.tip_radius)
    if options.path == "press":
        return VirtualDevice(press_path(target, depth=options.depth))
    if options.path == "circle":
        return VirtualDevice(circle_path(target))
    raise ClientError(f"unknown tool path {options.path!r}: push, press or circle")


async def _main(options: HapticOptions, out: Callable[[str], None]) -> dict[str, float]:
    async with Client(options.config) as client:
        device = make_device(options, client)
        out(joined_line(client, f"haptic tool: {options.settings.device} device, "
                                f"{options.driver} driver"))
        status = StatusLines(out, client.clock, options.quiet)
        counts = {"published": 0, "contacts": 0}

        def on_publish(sample: HapticSample, pdu: object) -> None:
            counts["published"] += 1
            counts["contacts"] += sample.contact
            status.tick(lambda: f"haptic: {counts['published']} HapticState PDUs published, "
                                f"{counts['contacts']} in contact")

        if isinstance(device, TerminalDevice):
            out(f"keys: {HELP}")
            with terminal_input(sys.stdin.fileno(), device.feed, out_fd=sys.stdout.fileno()):
                stats = await run_haptic(client, device, options.settings,
                                         duration=options.duration, stop=device.quit,
                                         on_publish=on_publish)
        else:
            with stop_on_signals() as stop:
                stats = await run_haptic(client, device, options.settings,
                                         duration=options.duration, stop=stop,
                                         on_publish=on_publish)
        out(stats.servo.line())
        if options.settings.realtime and not stats.servo.realtime:
            out("--realtime: SCHED_FIFO was refused (it needs root or CAP_SYS_NICE); the servo "
                "ran at normal priority")
        summary = {"servo_hz": stats.servo.rate, "p99_ms": stats.servo.error_p99 * 1e3,
                   "published": float(stats.published), "feedbacks": float(stats.feedbacks),
                   "contacts": float(stats.contacts), "peak_local_n": stats.peak_local_force}
        out(" ".join(f"{k}={v:g}" for k, v in summary.items()))
        return summary


def run_haptic_app(options: HapticOptions, out: Callable[[str], None] = print
                   ) -> dict[str, float]:
    if options.driver == "keyboard" and not sys.stdin.isatty():
        raise ClientError("the keyboard driver reads this terminal, but stdin is not a tty")
    with asyncio.Runner(loop_factory=new_event_loop) as runner:
        return runner.run(_main(options, out))

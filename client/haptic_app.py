"""``dve haptic``'s main: join with an avatar, pick the device, servo and publish.

With no options the virtual device presses the first crate of the world (the packaged
default world has several), so the whole loop runs against a local server without hardware.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass, field

from dve.protocol.transport import new_event_loop

from .client import Client
from .config import ClientConfig
from .errors import ClientError
from .haptic import HapticSettings, run_haptic
from .haptic_devices import HapticDevice, UdpBridgeDevice, VirtualDevice, circle_path, press_path

Vec3 = tuple[float, float, float]
HOVER = 0.03  # m above the surface where a stroke starts


@dataclass(frozen=True)
class HapticOptions:
    config: ClientConfig
    driver: str = "virtual"
    udp_port: int = 3010
    path: str = "press"
    at: Vec3 | None = None
    depth: float = 0.05
    duration: float | None = None
    settings: HapticSettings = field(default_factory=HapticSettings)


def default_target(client: Client) -> Vec3:
    """Just above the first crate's top, or above the avatar when the world has none."""
    world = client.world.loaded if client.world else None
    if world is not None:
        crates = sorted(name for name in world.bodies if name.startswith("crate"))
        if crates:
            w = world.world
            row = w.row(world.bodies[crates[0]])
            x, y, z = w.position[row]
            return (float(x), float(y), float(z + w.shape_dims[row][2] + HOVER))
    frame = client.frame()
    row = frame.find(client.avatar_key) if client.avatar_key is not None else -1
    if row < 0:
        raise ClientError("no crate in the world and no avatar seen: give --at X,Y,Z")
    x, y, z = frame.position[row]
    return (float(x) + 0.5, float(y), float(z))


def make_device(options: HapticOptions, target: Vec3) -> HapticDevice:
    if options.driver == "udp":
        return UdpBridgeDevice(options.udp_port, options.config.interface)
    if options.driver != "virtual":
        raise ClientError(f"unknown haptic driver {options.driver!r}: virtual or udp")
    if options.path == "press":
        return VirtualDevice(press_path(target, depth=options.depth))
    if options.path == "circle":
        return VirtualDevice(circle_path(target))
    raise ClientError(f"unknown tool path {options.path!r}: press or circle")


async def _main(options: HapticOptions, out: Callable[[str], None]) -> dict[str, float]:
    async with Client(options.config) as client:
        target = options.at or default_target(client)
        device = make_device(options, target)
        stats = await run_haptic(client, device, options.settings, duration=options.duration)
        out(stats.servo.line())
        summary = {"servo_hz": stats.servo.rate, "p99_ms": stats.servo.error_p99 * 1e3,
                   "published": float(stats.published), "feedbacks": float(stats.feedbacks),
                   "contacts": float(stats.contacts), "peak_local_n": stats.peak_local_force}
        out(" ".join(f"{k}={v:g}" for k, v in summary.items()))
        return summary


def run_haptic_app(options: HapticOptions, out: Callable[[str], None] = print
                   ) -> dict[str, float]:
    with asyncio.Runner(loop_factory=new_event_loop) as runner:
        return runner.run(_main(options, out))

"""The haptic client (seed chapter 4): render forces locally at 1 kHz, let the server
arbitrate the dynamic objects.

Force-feedback delay is felt from about 15 ms (damper) to 36 ms (spring), far below a
network round trip, so the servo thread computes the force itself with ``sim``'s god-object
model against a local copy of the nearby geometry: the static meshes and boxes of the world
description, and the dynamic bodies posed from the dead-reckoned stream (updated at frame
rate, as CHAI3D's slower simulation thread does). The tool's state is published as
HapticState at ``publish_rate``; the server's ForceFeedback, while fresh, is blended in.
Stiffness never exceeds the device profile's, which keeps the loop passive.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass

import numpy as np

from dve.client.client import Client
from dve.client.devices.haptic_drivers import HapticDevice, ToolState
from dve.client.devices.servo import ServoLoop, ServoStats
from dve.client.errors import ClientError
from dve.client.remote import Frame, entity_keys
from dve.protocol.codec import AnyPdu
from dve.protocol.extension import ForceFeedbackPdu, HapticStatePdu
from dve.protocol.records import EntityId
from dve.sim.haptics.device import DEVICES, DeviceProfile, Material
from dve.sim.haptics.rendering import HapticBody, HapticRenderer
from dve.sim.haptics.shapes import DistanceField, field_for_shape
from dve.sim.physics.shapes import Shape, ShapeType
from dve.sim.physics.worldfile import LoadedWorld

Vec3 = tuple[float, float, float]
_TOUCHABLE = (ShapeType.SPHERE, ShapeType.BOX, ShapeType.PLANE, ShapeType.MESH)


class UnknownDevice(ClientError):
    """A device profile name that is not in the table."""


def device_profile(name: str) -> DeviceProfile:
    try:
        return DEVICES[name]
    except KeyError:
        raise UnknownDevice(f"unknown haptic device {name!r}: {', '.join(DEVICES)}") from None


@dataclass(frozen=True)
class HapticSettings:
    device: str = "touch"
    servo_rate: float = 1000.0
    publish_rate: float = 100.0
    scene_radius: float = 3.0  # m around the tool whose bodies are rendered
    mesh_spacing: float = 0.02  # m, voxel size of mesh distance grids
    damping: float = 1.0  # N·s/m of the surfaces
    blend: float = 0.5  # weight of a fresh ForceFeedback against the local force
    feedback_timeout: float = 0.1  # s a ForceFeedback stays fresh
    #: m, the tool tip's radius: the server's tool body is a sphere of 5 cm
    #: (docs/SESSION_PROTOCOL.md), so the local forces start where its contacts do
    tip_radius: float = 0.05
    #: SCHED_FIFO for the servo thread where permitted (opt-in: it runs ahead of every
    #: ordinary process, a server on the same machine included)
    realtime: bool = False


class ToolSizedField:
    """A body's field grown by the tool tip's radius (the Minkowski sum, exact for the exact
    fields of spheres, boxes and planes): the point proxy then stands for the centre of a
    round tip, so the client feels contact where the server's tool sphere makes it."""

    def __init__(self, field: DistanceField, tip_radius: float) -> None:
        self.field = field
        self.tip_radius = tip_radius
        self.bounding_radius = field.bounding_radius + tip_radius

    def sample(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        phi, gradient = self.field.sample(points)
        return phi - self.tip_radius, gradient

    def potential_one(self, x: float, y: float, z: float) -> float:
        return self.field.potential_one(x, y, z) - self.tip_radius

    def sample_one(self, x: float, y: float, z: float) -> tuple[float, float, float, float]:
        phi, gx, gy, gz = self.field.sample_one(x, y, z)
        return phi - self.tip_radius, gx, gy, gz


class LocalScene:
    """Haptic bodies for the world's bodies near a point; dynamic ones follow the stream.

    ``site``/``application`` are the server's: entity ``n`` is world body ``n - 1``.
    ``tip_radius`` grows every body by the tool tip's radius (0: a point tip).
    """

    def __init__(self, loaded: LoadedWorld, site: int, application: int, centre: Vec3,
                 radius: float, material: Material, mesh_spacing: float,
                 tip_radius: float = 0.0) -> None:
        w = loaded.world
        rows = np.arange(w.count)
        near = np.linalg.norm(w.position[rows] - np.asarray(centre), axis=1) <= radius
        planes = w.shape_type[rows] == ShapeType.PLANE
        touchable = np.isin(w.shape_type[rows], [int(t) for t in _TOUCHABLE])
        chosen = rows[touchable & (near | planes)]
        self.bodies: list[HapticBody] = []
        ids = []
        for r in chosen.tolist():  # the handful of bodies around one tool
            kind = ShapeType(int(w.shape_type[r]))
            mesh = w.meshes[w.mesh_index[r]].mesh if kind == ShapeType.MESH else None
            shape = Shape(kind, tuple(w.shape_dims[r]), mesh=mesh)
            field = field_for_shape(shape, mesh_spacing)
            if tip_radius > 0.0:
                field = ToolSizedField(field, tip_radius)
            self.bodies.append(HapticBody(field, material, w.position[r], w.orientation[r]))
            ids.append((site, application, int(w.id[r]) + 1))
        self.keys = entity_keys(np.array(ids, np.int64).reshape(-1, 3))

    def follow(self, frame: Frame) -> int:
        """Pose the bodies the stream shows (a dropped or unseen one keeps its last pose)."""
        moved = 0
        for body, key in zip(self.bodies, self.keys.tolist(), strict=True):  # a handful
            row = frame.find(key)
            if row >= 0:
                body.set_pose(frame.position[row], frame.orientation[row])
                moved += 1
        return moved


@dataclass
class HapticSample:
    """What the servo thread last produced; replaced whole, so readers never see it torn."""

    time: float
    tool: ToolState
    local: Vec3
    force: Vec3
    contact: bool


class HapticLoop:
    """The servo thread's work: read the tool, local force, blend, clamp, write."""

    def __init__(self, device: HapticDevice, scene: LocalScene | None, profile: DeviceProfile,
                 settings: HapticSettings) -> None:
        self.device = device
        self.profile = profile
        self.settings = settings
        self.scene = scene
        self.renderer = HapticRenderer(scene.bodies if scene else [], profile)
        self.feedback: tuple[float, Vec3] | None = None  # (perf_counter time, force)
        self.latest: HapticSample | None = None
        self.servo = ServoLoop(self.tick, settings.servo_rate, realtime=settings.realtime)

    def start_in_this_thread(self) -> None:
        """Put the proxy on the tool and servo until the loop is told to stop (blocking)."""
        tool = self.device.read(time.perf_counter())
        self.renderer.reset(np.array([tool.position]))
        self.servo._run()

    def tick(self, now: float) -> None:
        tool = self.device.read(now)
        local = self.renderer.step_tool(0, *tool.position, *tool.velocity)
        force = local
        feedback = self.feedback
        if feedback is not None and now - feedback[0] < self.settings.feedback_timeout:
            w = self.settings.blend
            force = tuple((1.0 - w) * a + w * b for a, b in zip(local, feedback[1], strict=True))
        magnitude = math.sqrt(sum(f * f for f in force))
        if magnitude > self.profile.max_force:
            force = tuple(f * self.profile.max_force / magnitude for f in force)
        self.device.write(force)  # type: ignore[arg-type]
        contact = bool(self.renderer.contact_body[0] >= 0)
        self.latest = HapticSample(now, tool, local, force, contact)  # type: ignore[arg-type]


def haptic_state(entity: EntityId, sample: HapticSample, timestamp: float) -> HapticStatePdu:
    tool = sample.tool
    return HapticStatePdu(entity_id=entity, tool_position=tool.position,
                          tool_orientation=tool.orientation, tool_velocity=tool.velocity,
                          commanded_force=sample.force, timestamp=timestamp,
                          buttons=tool.buttons[:32])


@dataclass
class HapticRunStats:
    servo: ServoStats
    published: int
    feedbacks: int
    contacts: int
    peak_local_force: float


def _poses(bodies: list[HapticBody]) -> np.ndarray:
    return np.array([(*b.position, *b.orientation) for b in bodies]).reshape(-1, 7)


async def run_haptic(client: Client, device: HapticDevice, settings: HapticSettings,
                     duration: float | None = None, loaded: LoadedWorld | None = None,
                     on_publish=None, stop: asyncio.Event | None = None) -> HapticRunStats:
    """Servo the device in its own process while publishing HapticState from here, for
    ``duration`` seconds or until ``stop`` is set (the user quit)."""
    from dve.client.devices.servo_process import ServoProcess

    profile = device_profile(settings.device)
    material = Material(stiffness=profile.max_stiffness, damping=settings.damping)
    tool = device.read(time.perf_counter())
    scene = None
    world = loaded or (client.world.loaded if client.world else None)
    frame = client.frame()
    if world is not None and len(frame):
        site, app = int(frame.keys[0] >> 32), int((frame.keys[0] >> 16) & 0xFFFF)
        scene = LocalScene(world, site, app, tool.position, settings.scene_radius, material,
                           settings.mesh_spacing, settings.tip_radius)
        scene.follow(frame)
    bodies = scene.bodies if scene else []
    servo = ServoProcess(lambda: HapticLoop(device, scene, profile, settings), len(bodies))
    counts = {"feedbacks": 0}

    def on_pdu(pdu: AnyPdu) -> None:
        if isinstance(pdu, ForceFeedbackPdu):
            servo.set_feedback(tuple(map(float, pdu.force)))
            counts["feedbacks"] += 1

    client.listeners.append(on_pdu)
    published = contacts = 0
    peak = 0.0
    period = 1.0 / settings.publish_rate
    servo.start()
    start = client.clock()
    try:
        while (duration is None or client.clock() - start < duration) and not (
                stop is not None and stop.is_set()):
            if not servo.alive:
                raise ClientError("the haptic servo process died")
            if client.failure is not None:
                raise client.failure
            if scene is not None and scene.follow(client.frame()):
                servo.set_poses(_poses(bodies))
            sample = servo.latest()
            welcome = client.welcome  # read each time: a rejoin or relay switch renews it
            if sample is not None and welcome is not None:
                entity = welcome.avatar or EntityId(welcome.site, welcome.application, 0)
                pdu = haptic_state(entity, sample, client.clock())
                await client.send([pdu])
                published += 1
                contacts += sample.contact
                peak = max(peak, math.sqrt(sum(f * f for f in sample.local)))
                if on_publish is not None:
                    on_publish(sample, pdu)
            await asyncio.sleep(period)
    finally:
        client.listeners.remove(on_pdu)
        stats = servo.stop()
        device.close()
    return HapticRunStats(stats, published, counts["feedbacks"], contacts, peak)

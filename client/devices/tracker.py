"""The tracking client (seed chapters 2 and 8): filter raw sensor samples, publish them.

Raw samples go through ``sim``'s Kalman filters (positions: constant-velocity Kalman filter;
orientations: quaternion EKF) and are predicted ``latency`` seconds ahead to hide the
pipeline's delay. A sensor without a fresh sample holds its last filtered pose for
``hold`` seconds, then is reported lost. Poses are published as TrackerState at the device
rate; the server drives the avatar's head (sensor 0) and hands (1, 2) from them.

Tracker space is anchored to the world once: the offset that puts the first head sample
on the avatar (calibration, as a VR system's origin setup does), since the server takes
the head pose as the avatar's pose.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from dve.client.client import Client
from dve.client.devices.tracker_sources import TrackerSample
from dve.client.errors import ClientError
from dve.protocol.extension import TrackerSensor, TrackerStatePdu
from dve.sim.tracking.kinematic import KinematicKalmanFilter
from dve.sim.tracking.orientation import OrientationEKF

DEFAULT_RATE = 120.0  # Hz, a typical VR tracker
ANCHOR_WAIT = 5.0  # s to wait for the own avatar before anchoring


class Source(Protocol):
    def sample(self, t: float) -> TrackerSample: ...


@dataclass(frozen=True)
class FilterSettings:
    """Kalman settings; ``kalman=False`` passes raw samples through (hold and loss still apply)."""

    kalman: bool = True
    latency: float = 0.0  # s of prediction ahead
    process_noise: float = 10.0  # m²/s³, white acceleration: head bob is about 4 m/s² at 2 Hz
    measurement_noise: float = 1e-6  # m², optical tracker jitter of about 1 mm
    angular_noise: float = 50.0
    orientation_noise: float = 1e-5
    hold: float = 0.25  # s a silent sensor keeps its last pose before it is lost


@dataclass
class FilteredPoses:
    position: np.ndarray
    orientation: np.ndarray
    velocity: np.ndarray
    angular_velocity: np.ndarray
    lost: np.ndarray


class TrackerFilter:
    """Filtering, prediction, hold and loss for every sensor of one source."""

    def __init__(self, first: TrackerSample, settings: FilterSettings) -> None:
        self.settings = settings
        self.positions = KinematicKalmanFilter(
            first.position,
            process_noise=settings.process_noise,
            measurement_noise=settings.measurement_noise,
        )
        self.orientations = OrientationEKF(
            first.orientation,
            angular_noise=settings.angular_noise,
            measurement_noise=settings.orientation_noise,
        )
        self.held_position = first.position.copy()
        self.held_orientation = first.orientation.copy()
        self.last_seen = np.full(first.sensors, first.time)
        self.time = first.time

    def step(self, sample: TrackerSample) -> FilteredPoses:
        s = self.settings
        dt = max(sample.time - self.time, 1e-4)
        self.time = sample.time
        valid = sample.valid
        if s.kalman:
            self.positions.predict(dt)
            self.positions.update(sample.position, valid=valid)
            self.orientations.predict(dt)
            current = self.orientations.orientation
            self.orientations.update(np.where(valid[:, None], sample.orientation, current))
            position = self.positions.predict_ahead(s.latency)
            orientation = self.orientations.predict_ahead(s.latency)
            velocity = self.positions.velocity
            angular = self.orientations.angular_velocity
        else:
            position, orientation = sample.position, sample.orientation
            velocity = np.zeros_like(position)
            angular = np.zeros_like(position)
        self.last_seen[valid] = sample.time
        self.held_position[valid] = position[valid]
        self.held_orientation[valid] = orientation[valid]
        silent = ~valid
        velocity = np.where(silent[:, None], 0.0, velocity)
        angular = np.where(silent[:, None], 0.0, angular)
        return FilteredPoses(
            self.held_position.copy(),
            self.held_orientation.copy(),
            velocity,
            angular,
            sample.time - self.last_seen > s.hold,
        )


def tracker_pdu(
    avatar, poses: FilteredPoses, sample: TrackerSample, timestamp: float, offset: np.ndarray
) -> TrackerStatePdu:
    """TrackerState of every sensor (world frame: tracker space plus the anchor offset)."""
    position = poses.position + offset
    sensors = tuple(
        TrackerSensor(
            sensor=i,
            position=tuple(position[i]),
            orientation=tuple(poses.orientation[i]),
            timestamp=timestamp,
            linear_velocity=tuple(poses.velocity[i]),
            angular_velocity=tuple(poses.angular_velocity[i]),
            lost=bool(poses.lost[i]),
        )
        for i in range(len(position))
    )
    return TrackerStatePdu(
        entity_id=avatar, sensors=sensors, buttons=sample.buttons[:256], analog=sample.analog[:128]
    )


@dataclass
class TrackerStats:
    published: int = 0
    lost_reports: int = 0
    started: float = 0.0
    last: float = 0.0

    def rate(self) -> float:
        span = self.last - self.started
        return self.published / span if span > 0 else 0.0


async def anchor_offset(
    client: Client, first: TrackerSample, timeout: float = ANCHOR_WAIT
) -> np.ndarray:
    """Offset that puts the first head sample on the avatar."""
    key = client.avatar_key
    if key is None:
        raise ClientError("the tracker needs an avatar (join with wants_avatar)")
    deadline = client.clock() + timeout
    while True:
        frame = client.frame()
        row = frame.find(key)
        if row >= 0:
            offset = frame.position[row] - first.position[0]
            return offset
        if client.clock() > deadline:
            raise ClientError(f"own avatar not seen within {timeout:g} s")
        await asyncio.sleep(0.02)


async def run_tracker(
    client: Client,
    source: Source,
    *,
    rate: float = DEFAULT_RATE,
    duration: float | None = None,
    settings: FilterSettings | None = None,
    anchor: bool = True,
    on_publish: Callable[[float, TrackerStatePdu], None] | None = None,
    stop: asyncio.Event | None = None,
) -> TrackerStats:
    """Publish the source's filtered poses at ``rate`` until ``duration`` passes or ``stop``
    is set (Ctrl-C)."""
    settings = settings or FilterSettings()
    start = client.clock()
    first = source.sample(0.0)
    offset = await anchor_offset(client, first) if anchor else np.zeros(3)
    filt = TrackerFilter(first, settings)
    stats = TrackerStats(started=client.clock())
    period = 1.0 / rate
    deadline = client.clock()
    while (duration is None or client.clock() - start < duration) and not (
            stop is not None and stop.is_set()):
        if client.failure is not None:
            raise client.failure
        now = client.clock()
        sample = source.sample(now - start)
        poses = filt.step(sample)
        if client.session.joined:
            pdu = tracker_pdu(client.welcome.avatar, poses, sample, now, offset)
            await client.send([pdu])
            stats.published += 1
            stats.lost_reports += int(poses.lost.sum())
            stats.last = now
            if on_publish is not None:
                on_publish(now, pdu)
        deadline = max(deadline + period, client.clock() - period)  # behind: skip, never burst
        await asyncio.sleep(max(0.0, deadline - client.clock()))
    return stats

"""Putting resting bodies to sleep, island by island.

A body is *quiet* once it has moved slower than the thresholds for ``time_to_sleep``
seconds. Rotation counts as quiet below ``angular_threshold`` or when the surface speed it
gives the body (angular speed times the bounding radius) is below ``linear_threshold``: a
ball rolling slower than a sliding box that would sleep is just as much at rest, and a pure
angular threshold would keep a small slow ball (0.04 m/s at r = 0.15 m is 0.27 rad/s)
awake forever. Bodies joined by contacts form an island (found by vectorized union-find with
pointer jumping); an island sleeps only when all its bodies are quiet, so a quiet box under
a moving one stays awake. Sleeping bodies are skipped by integration and act as static in
the solver until something awake touches them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dve.sim.physics.geometry import norm
from dve.sim.physics.shapes import bounding_radius
from dve.sim.physics.world import DYNAMIC, KINEMATIC, World


@dataclass(frozen=True)
class SleepConfig:
    enabled: bool = True
    linear_threshold: float = 0.05  # m/s
    angular_threshold: float = 0.1  # rad/s
    time_to_sleep: float = 0.5  # s


def islands(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Component label (smallest member row) of every row, given edges ``a - b``."""
    label = np.arange(n)
    if a.shape[0] == 0:
        return label
    while True:
        low = np.minimum(label[a], label[b])
        before = label.copy()
        np.minimum.at(label, a, low)
        np.minimum.at(label, b, low)
        label = label[label]
        label = label[label]
        if np.array_equal(label, before):
            return label


def wake_touched(world: World, a: np.ndarray, b: np.ndarray, config: SleepConfig) -> None:
    """Wake sleeping bodies touched by an awake dynamic body or a moving kinematic one."""
    kind, awake = world.kind, world.awake
    speed = norm(world.linear_velocity) + norm(world.angular_velocity)
    pusher = ((kind == DYNAMIC) & awake) | (
        (kind == KINEMATIC) & (speed > config.linear_threshold))
    sleeper = (kind == DYNAMIC) & ~awake
    woken = np.concatenate((b[pusher[a] & sleeper[b]], a[pusher[b] & sleeper[a]]))
    awake[woken] = True
    world.sleep_time[woken] = 0.0


def update_sleep(world: World, dt: float, a: np.ndarray, b: np.ndarray,
                 config: SleepConfig) -> None:
    """Advance quiet timers and put whole quiet islands to sleep."""
    if not config.enabled:
        return
    dyn = world.kind == DYNAMIC
    awake_dyn = dyn & world.awake
    turn_limit = np.maximum(config.angular_threshold, config.linear_threshold
                            / bounding_radius(world.shape_type, world.shape_dims))
    quiet = (norm(world.linear_velocity) < config.linear_threshold) & (
        norm(world.angular_velocity) < turn_limit)
    world.sleep_time[:] = np.where(awake_dyn & quiet, world.sleep_time + dt,
                                   np.where(awake_dyn, 0.0, world.sleep_time))
    link = dyn[a] & dyn[b]
    label = islands(world.count, a[link], b[link])
    island_min = np.full(world.count, np.inf)
    np.minimum.at(island_min, label, np.where(dyn, world.sleep_time, np.inf))
    asleep = dyn & (island_min[label] >= config.time_to_sleep)
    newly = asleep & world.awake
    world.awake[asleep] = False
    world.linear_velocity[newly] = 0.0
    world.angular_velocity[newly] = 0.0

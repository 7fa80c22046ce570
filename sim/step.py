"""One simulation step: the public entry point of the physics core.

``step(world, dt)`` mutates the world and returns what happened. Time is an argument:
nothing here reads a clock, opens a socket or keeps global state, and the same world and
inputs give bit-identical results (the replay issue relies on it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .backend import select_backend
from .collision import CollisionCache, CollisionConfig, find_contacts
from .contacts import Contacts
from .coupling import apply_couplings
from .events import CollisionEvents, begin_touch_events, touching_pairs
from .integrate import integrate_positions, kinematic_velocities
from .sleep import SleepConfig, update_sleep, wake_touched
from .solver import SolverCache, SolverConfig, pair_keys, solve
from .world import BodyKind, World


@dataclass(frozen=True)
class StepConfig:
    """Everything that tunes a step; the defaults suit 60-240 Hz."""

    collision: CollisionConfig = field(default_factory=CollisionConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    sleep: SleepConfig = field(default_factory=SleepConfig)
    event_impulse: float = 0.05  # N s: weaker first touches raise no event
    backend: str = "numpy"  # "numpy" (reference, bit-reproducible), "opencl" or "auto"


@dataclass
class StepCache:
    """What the step keeps between calls; lives in ``world.contact_cache``."""

    collision: CollisionCache = field(default_factory=CollisionCache)
    solver: SolverCache = field(default_factory=SolverCache.empty)
    touching: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    backend_name: str = ""
    backend: Any = None


@dataclass
class StepResult:
    """Outputs of one step."""

    events: CollisionEvents
    contacts: Contacts
    normal_impulse: np.ndarray  # per contact

    @property
    def active_contacts(self) -> int:
        """Contacts that pushed (positive impulse) this step."""
        return int(np.count_nonzero(self.normal_impulse > 0.0))


DEFAULT_CONFIG = StepConfig()


def step(world: World, dt: float, config: StepConfig = DEFAULT_CONFIG) -> StepResult:
    """Advance ``world`` by ``dt`` seconds."""
    if not dt > 0.0:
        raise ValueError(f"dt must be positive, got {dt}")
    cache = world.contact_cache
    if not isinstance(cache, StepCache):
        cache = world.contact_cache = StepCache()
    if cache.backend_name != config.backend:
        cache.backend, cache.backend_name = select_backend(config.backend), config.backend
    targets = kinematic_velocities(world, dt)
    apply_couplings(world, dt)
    contacts = find_contacts(world, dt, config.collision, cache.collision, cache.backend)
    if config.sleep.enabled:
        wake_touched(world, contacts.a, contacts.b, config.sleep)
    result, cache.solver = solve(world, contacts, dt, config.solver, cache.solver,
                                 cache.backend)
    moving = (world.kind == BodyKind.DYNAMIC) & world.awake
    rows = slice(None) if moving.all() else moving  # no gathers when everything moves
    world.linear_velocity[rows] = result.linear_velocity[rows]
    world.angular_velocity[rows] = result.angular_velocity[rows]
    integrate_positions(world, dt, result.displacement, result.rotation, targets,
                        cache.backend)
    touching = result.normal_impulse > 0.0
    update_sleep(world, dt, contacts.a[touching], contacts.b[touching], config.sleep)
    pair = pair_keys(world.id[contacts.a], world.id[contacts.b])
    events = begin_touch_events(contacts, pair, result.normal_impulse, result.relative_velocity,
                                cache.touching, world.id, config.event_impulse)
    cache.touching = touching_pairs(pair, result.normal_impulse)
    world.time += dt
    return StepResult(events, contacts, result.normal_impulse)

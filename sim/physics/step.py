"""One simulation step: the public entry point of the physics core.

``step(world, dt)`` mutates the world and returns what happened. Time is an argument:
nothing here reads a clock, opens a socket or keeps global state, and the same world and
inputs give bit-identical results (the replay issue relies on it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dve.sim.physics.backend import select_backend
from dve.sim.physics.collision import CollisionCache, CollisionConfig, find_contacts
from dve.sim.physics.contacts import Contacts
from dve.sim.physics.coupling import apply_couplings, table
from dve.sim.physics.events import CollisionEvents, begin_touch_events, touching_pairs
from dve.sim.physics.integrate import integrate_positions, kinematic_velocities
from dve.sim.physics.sleep import SleepConfig, update_sleep, wake_touched
from dve.sim.physics.solver import SolverCache, SolverConfig, pair_keys, solve
from dve.sim.physics.world import DYNAMIC, KINEMATIC, World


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
    #: The world's bodies (count, next id, static version) when the last full step found
    #: nothing that could move and no contact; None otherwise (see ``step``).
    rest: tuple[int, int, int] | None = None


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


def _bodies_key(world: World) -> tuple[int, int, int]:
    """Changes when a body is added or removed, or static geometry changes."""
    return world.count, world.next_id, world.static_version


def _still(world: World) -> bool:
    """Nothing can move in this step: every dynamic body sleeps, and no kinematic or
    coupled body could push one (a kinematic body integrates its pose every step)."""
    kind = world.kind
    return (not np.any(kind == KINEMATIC) and not np.any(world.awake[
        kind == DYNAMIC]) and table(world).body.shape[0] == 0)


def _resting_result() -> StepResult:
    """What a full step of a world at rest returns: no contact, no event."""
    return StepResult(CollisionEvents.empty(), Contacts.empty(), np.zeros(0))


def step(world: World, dt: float, config: StepConfig = DEFAULT_CONFIG) -> StepResult:
    """Advance ``world`` by ``dt`` seconds.

    A world at rest (nothing can move, and the previous step already found it so, with no
    contact) only advances its clock: a full step would change nothing else, so a resting
    world costs a few array checks instead of a broad phase and a solve.
    """
    if not dt > 0.0:
        raise ValueError(f"dt must be positive, got {dt}")
    cache = world.contact_cache
    if not isinstance(cache, StepCache):
        cache = world.contact_cache = StepCache()
    if cache.backend_name != config.backend:
        cache.backend, cache.backend_name = select_backend(config.backend), config.backend
    still = _still(world)
    if still and cache.rest == _bodies_key(world):
        world.time += dt
        return _resting_result()
    targets = kinematic_velocities(world, dt)
    apply_couplings(world, dt)
    contacts = find_contacts(world, dt, config.collision, cache.collision, cache.backend)
    if config.sleep.enabled:
        wake_touched(world, contacts.a, contacts.b, config.sleep)
    result, cache.solver = solve(world, contacts, dt, config.solver, cache.solver,
                                 cache.backend)
    moving = (world.kind == DYNAMIC) & world.awake
    rows = slice(None) if moving.all() else moving  # no gathers when everything moves
    world.linear_velocity[rows] = result.linear_velocity[rows]
    world.angular_velocity[rows] = result.angular_velocity[rows]
    integrate_positions(world, dt, result.displacement, result.rotation, targets,
                        cache.backend)
    # Islands join over every contact that wake_touched would wake through, not only the
    # pushing ones: else two balls side by side fall asleep in turn and wake each other.
    update_sleep(world, dt, contacts.a, contacts.b, config.sleep)
    pair = pair_keys(world.id[contacts.a], world.id[contacts.b])
    events = begin_touch_events(contacts, pair, result.normal_impulse, result.relative_velocity,
                                cache.touching, world.id, config.event_impulse)
    cache.touching = touching_pairs(pair, result.normal_impulse)
    cache.rest = _bodies_key(world) if still and not len(contacts) else None
    world.time += dt
    return StepResult(events, contacts, result.normal_impulse)

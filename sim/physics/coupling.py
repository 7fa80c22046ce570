"""Virtual coupling: a dynamic body pulled towards a target pose by a spring-damper.

Haptic tools drive a proxy this way: the proxy collides like any dynamic body but follows
the device pose, and the force it may exert is limited so it cannot crush the scene. The
spring is integrated implicitly, so any stiffness is stable at any step size. Couplings
are kept as a small struct-of-arrays table on the world (one row per coupled body).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dve.sim.errors import BodyError
from dve.sim.physics.integrate import rotation_vector
from dve.sim.physics.world import BodyKind, World


@dataclass
class Coupling:
    """Spring-damper parameters of one coupled body (stiffness per unit mass / inertia)."""

    body: int
    target_position: np.ndarray
    target_orientation: np.ndarray
    stiffness: float = 400.0  # 1/s^2: natural frequency^2
    damping: float = 40.0  # 1/s
    max_force: float = 100.0  # N
    max_torque: float = 10.0  # N m


@dataclass
class CouplingTable:
    """All couplings of a world, one row each."""

    body: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    target_position: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    target_orientation: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    params: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # k, c, F, T


def table(world: World) -> CouplingTable:
    """The world's coupling table (created on first use)."""
    t = getattr(world, "couplings", None)
    if t is None:
        t = CouplingTable()
        world.couplings = t  # type: ignore[attr-defined]
    return t


def couple(world: World, c: Coupling) -> None:
    """Attach or update the coupling of one dynamic body."""
    if world.kind[world.row(c.body)] != BodyKind.DYNAMIC:
        raise BodyError("only dynamic bodies can be virtually coupled")
    t = table(world)
    row = np.nonzero(t.body == c.body)[0]
    values = (np.asarray(c.target_position, float), np.asarray(c.target_orientation, float),
              np.array([c.stiffness, c.damping, c.max_force, c.max_torque]))
    if row.shape[0]:
        t.target_position[row[0]], t.target_orientation[row[0]], t.params[row[0]] = values
        return
    t.body = np.append(t.body, c.body)
    t.target_position = np.vstack((t.target_position, values[0]))
    t.target_orientation = np.vstack((t.target_orientation, values[1]))
    t.params = np.vstack((t.params, values[2]))


def apply_couplings(world: World, dt: float) -> None:
    """Change coupled bodies' velocities by the (clamped) implicit spring-damper force."""
    t = table(world)
    alive = world.alive(t.body)
    if not np.all(alive):
        t.body, t.target_position = t.body[alive], t.target_position[alive]
        t.target_orientation, t.params = t.target_orientation[alive], t.params[alive]
    if t.body.shape[0] == 0:
        return
    rows = world.rows(t.body)
    k, c = t.params[:, 0:1], t.params[:, 1:2]
    err = t.target_position - world.position[rows]
    ang_err = rotation_vector(world.orientation[rows], t.target_orientation)
    for vel, e, limit, inv in (
        (world.linear_velocity, err, t.params[:, 2], np.repeat(world.inv_mass[rows][:, None], 3,
                                                              axis=1)),
        (world.angular_velocity, ang_err, t.params[:, 3], world.inv_inertia[rows]),
    ):
        v = vel[rows]
        # Implicit: v' = (v + dt k e) / (1 + dt c + dt^2 k), per unit mass.
        v_new = (v + dt * k * e) / (1.0 + dt * c + dt * dt * k)
        force = (v_new - v) / dt / np.where(inv > 0.0, inv, np.inf)
        mag = np.linalg.norm(force, axis=1)
        scale = np.where(mag > limit, limit / np.where(mag > 0.0, mag, 1.0), 1.0)
        vel[rows] = v + (v_new - v) * scale[:, None]
    world.awake[rows] = True
    world.sleep_time[rows] = 0.0

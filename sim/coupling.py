"""Virtual coupling: a dynamic body pulled towards a target pose by a spring-damper.

Haptic tools drive a proxy this way: the proxy collides like any dynamic body but follows
the device pose, and the force it may exert is limited so it cannot crush the scene. The
spring is integrated implicitly, so any stiffness is stable at any step size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import BodyError
from .integrate import rotation_vector
from .world import BodyKind, World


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


def couplings(world: World) -> dict[int, Coupling]:
    """The world's couplings by body id (created on first use)."""
    table = getattr(world, "_couplings", None)
    if table is None:
        table = {}
        world._couplings = table  # type: ignore[attr-defined]
    return table


def couple(world: World, coupling: Coupling) -> None:
    """Attach or update a coupling; the body must be dynamic."""
    if world.kind[world.row(coupling.body)] != BodyKind.DYNAMIC:
        raise BodyError("only dynamic bodies can be virtually coupled")
    couplings(world)[coupling.body] = coupling


def apply_couplings(world: World, dt: float) -> None:
    """Change coupled bodies' velocities by the (clamped) implicit spring-damper force."""
    table = couplings(world)
    table = {k: c for k, c in table.items() if k in world}
    world._couplings = table  # type: ignore[attr-defined]
    if not table:
        return
    cs = list(table.values())
    rows = world.rows([c.body for c in cs])
    k = np.array([c.stiffness for c in cs])[:, None]
    c = np.array([c.damping for c in cs])[:, None]
    fmax = np.array([x.max_force for x in cs])
    tmax = np.array([x.max_torque for x in cs])
    err = np.stack([x.target_position for x in cs]) - world.position[rows]
    ang_err = rotation_vector(world.orientation[rows], np.stack([x.target_orientation for x in cs]))
    for vel, e, limit, inv in (
        (world.linear_velocity, err, fmax, world.inv_mass[rows][:, None] * np.ones((1, 3))),
        (world.angular_velocity, ang_err, tmax, world.inv_inertia[rows]),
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

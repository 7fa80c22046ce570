"""Semi-implicit (symplectic) Euler: the solver updates velocities from gravity and
contacts each sub-step and then positions from the new velocities; this module applies the
resulting motion. Kinematic bodies turn their pose targets into velocities here."""

from __future__ import annotations

from typing import Any

import numpy as np

from dve.sim import quat
from dve.sim.physics.world import DYNAMIC, KINEMATIC, World


def rotation_vector(q_from: np.ndarray, q_to: np.ndarray) -> np.ndarray:
    """Axis * angle of the shortest rotation taking ``q_from`` to ``q_to`` (world frame)."""
    d = quat.multiply(q_to, quat.conjugate(q_from))
    d = np.where(d[:, 3:4] < 0.0, -d, d)
    s = np.linalg.norm(d[:, :3], axis=1)
    angle = 2.0 * np.arctan2(s, d[:, 3])
    return d[:, :3] * np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)[:, None]


def kinematic_velocities(world: World, dt: float) -> np.ndarray:
    """Give kinematic bodies with a pose target the velocity that reaches it in ``dt``."""
    rows = np.nonzero(world.has_target & (world.kind == KINEMATIC))[0]
    world.linear_velocity[rows] = (world.target_position[rows] - world.position[rows]) / dt
    world.angular_velocity[rows] = rotation_vector(world.orientation[rows],
                                                   world.target_orientation[rows]) / dt
    return rows


def integrate_positions(world: World, dt: float, displacement: np.ndarray,
                        rotation: np.ndarray, targets: np.ndarray, backend: Any = None) -> None:
    """Move bodies by the solver's displacement and rotation; targets land exactly."""
    moving = ((world.kind == DYNAMIC) & world.awake) | (world.kind == KINEMATIC)
    rows = np.nonzero(moving)[0]
    if backend is not None and backend.name == "opencl":
        backend.integrate(world.position, world.orientation, displacement, rotation, rows)
    else:
        every = slice(None) if len(rows) == world.count else rows  # no gathers when all move
        world.position[every] += displacement[every]
        world.orientation[every] = quat.integrate(world.orientation[every],
                                                  rotation[every] / dt, dt)
    world.position[targets] = world.target_position[targets]
    world.orientation[targets] = world.target_orientation[targets]
    world.has_target[targets] = False

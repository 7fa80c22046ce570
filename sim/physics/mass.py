"""Mass and principal inertia of shapes from their dimensions and density.

Inertia is returned as the diagonal in the body frame (the shapes are built in their
principal frames), which is all the solver needs: ``I_world = R diag(I) R^T``.
"""

from __future__ import annotations

import numpy as np

from dve.sim.physics.shapes import ShapeType


def mass_properties(
    shape_type: np.ndarray, dims: np.ndarray, density: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(mass (n,), inertia_diag (n, 3))`` for solid shapes of uniform density.

    Planes and meshes have no finite volume; they get zero mass (static only).
    """
    shape_type = np.asarray(shape_type)
    dims = np.asarray(dims, dtype=float).reshape(-1, 3)
    density = np.broadcast_to(np.asarray(density, dtype=float), shape_type.shape)
    n = shape_type.shape[0]
    mass = np.zeros(n)
    inertia = np.zeros((n, 3))

    s = shape_type == ShapeType.SPHERE
    r = dims[s, 0]
    mass[s] = density[s] * 4.0 / 3.0 * np.pi * r**3
    inertia[s] = (0.4 * mass[s] * r**2)[:, None]

    b = shape_type == ShapeType.BOX
    full = 2.0 * dims[b]
    mass[b] = density[b] * np.prod(full, axis=1)
    sq = full**2
    inertia[b] = mass[b][:, None] / 12.0 * np.stack(
        (sq[:, 1] + sq[:, 2], sq[:, 0] + sq[:, 2], sq[:, 0] + sq[:, 1]), axis=1
    )

    c = shape_type == ShapeType.CAPSULE
    r, h = dims[c, 0], dims[c, 1]
    m_cyl = density[c] * np.pi * r**2 * 2.0 * h
    m_caps = density[c] * 4.0 / 3.0 * np.pi * r**3
    mass[c] = m_cyl + m_caps
    i_axial = m_cyl * r**2 / 2.0 + m_caps * 0.4 * r**2
    i_trans = m_cyl * (r**2 / 4.0 + (2.0 * h) ** 2 / 12.0) + m_caps * (
        0.4 * r**2 + h**2 + 0.75 * h * r
    )
    inertia[c] = np.stack((i_trans, i_trans, i_axial), axis=1)
    return mass, inertia


def scale_to_mass(
    mass: np.ndarray, inertia: np.ndarray, wanted: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rescale inertia so a body has the explicitly requested mass (same mass distribution)."""
    factor = np.where(mass > 0.0, wanted / np.where(mass > 0.0, mass, 1.0), 0.0)
    return wanted.astype(float), inertia * factor[:, None]

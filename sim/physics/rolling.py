"""Rolling resistance: an angular impulse at each contact that opposes the relative
angular velocity of the two bodies, vectorized over contacts.

Why: a ball or barrel rolling without slipping loses no energy to Coulomb friction (the
contact point does not slide), so without this it rolls forever. Real ones stop because
the contact patch deforms and the normal force acts slightly ahead of the contact point
(hysteresis); that is a torque ``mu_r * N * r`` against the rolling, with ``mu_r`` the
dimensionless coefficient of rolling resistance of the tables (``F = mu_r * N``).

The model is the angular contact constraint of Bullet's rolling and spinning friction and
of MuJoCo's ``condim = 6`` (whose length-valued coefficient is our ``mu_r * r``): per
contact an angular impulse ``L`` on body b (``-L`` on a) drives ``w_b - w_a`` towards
zero, bounded by a cone ``|L| <= mu_r * lambda_n * r`` where ``lambda_n`` is the contact's
normal impulse over the step and ``r`` the distance from the moving body's centre to the
contact point (the smaller one when both move). The whole relative angular velocity is
resisted, so spin about the contact normal (which keeps a ball on the spot from ever
resting) stops as well. The pair's coefficient is the larger of the two bodies' values:
the softer body's hysteresis dominates, and a hard floor must not cancel a rubber ball's.
It acts only where a round body (sphere or capsule) touches: a box does not roll but tips,
and the Coulomb friction of its several contact points already resists its spin, so its
contacts (most of a resting world's) cost the pass nothing.

It runs as a pass after the contact sub-steps (like restitution), with projected
Gauss-Seidel over the same colour batches, so every backend shares it and a world whose
coefficients are all zero pays a few array operations per step and nothing else.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dve.sim.physics.geometry import norm
from dve.sim.physics.shapes import ShapeType
from dve.sim.physics.world import World

_TINY = 1e-30  # N m s: angular impulses below this count as zero (no overflow in 1/mag)


#: Whether a shape code is round, as a lookup table: one gather per contact side instead of
#: four comparisons with IntEnum members (each several times a plain comparison's cost).
_ROUND = np.isin(np.arange(max(ShapeType) + 1), [ShapeType.SPHERE, ShapeType.CAPSULE])


def pair_coefficients(world: World, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``mu_r`` of each contact between world rows ``a`` and ``b``: the larger of the two
    bodies' values where one of them is round, else 0."""
    shape = world.shape_type
    round_ = _ROUND[shape[a]] | _ROUND[shape[b]]
    coefficient = world.rolling_resistance
    return np.where(round_, np.maximum(coefficient[a], coefficient[b]), 0.0)


def resist_rolling(bodies: Any, colors: list[np.ndarray], a: np.ndarray, b: np.ndarray,
                   ra: np.ndarray, rb: np.ndarray, coefficient: np.ndarray,
                   normal_impulse: np.ndarray, iterations: int) -> None:
    """Apply rolling resistance to ``bodies.w`` in place.

    ``bodies`` is the solver's body set (``w``, ``inv_mass``, world-frame
    ``inv_inertia``), ``a``/``b`` index it per contact, ``colors`` are the contact batches
    in which no moving body repeats, ``coefficient`` is the pair's ``mu_r`` and
    ``normal_impulse`` the contact's normal impulse over the whole step.
    """
    if not coefficient.any():
        return
    moving = bodies.inv_mass > 0.0
    ma, mb = moving[a], moving[b]
    active = (coefficient > 0.0) & (normal_impulse > 0.0) & (ma | mb)
    if not active.any():
        return
    lever = np.minimum(np.where(ma, norm(ra), np.inf), np.where(mb, norm(rb), np.inf))
    bound = coefficient * normal_impulse * np.where(active, lever, 0.0)
    inv_a, inv_b = bodies.inv_inertia[a], bodies.inv_inertia[b]
    # the effective mass of the angular constraint, (I_a^-1 + I_b^-1)^-1, in one call
    mass = np.zeros_like(inv_a)
    mass[active] = np.linalg.inv(inv_a[active] + inv_b[active])
    batches = [(a[idx], b[idx], mass[idx], inv_a[idx], inv_b[idx], bound[idx],
                np.zeros((idx.shape[0], 3)))
               for idx in (c[active[c]] for c in colors) if idx.shape[0]]
    w = bodies.w
    for _ in range(iterations):
        for ia, ib, k, ka, kb, limit, impulse in batches:
            new = impulse - (k @ (w[ib] - w[ia])[:, :, None])[:, :, 0]
            new *= np.minimum(limit / np.maximum(norm(new), _TINY), 1.0)[:, None]
            change = (new - impulse)[:, :, None]
            w[ia] -= (ka @ change)[:, :, 0]
            w[ib] += (kb @ change)[:, :, 0]
            impulse[:] = new

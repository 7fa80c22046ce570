"""The cheap, conservative cut over candidate pairs, before any per-medium work.

A candidate (observer row, entity at a position of the cell table) survives when it lies within
the observer's all-around radius, or within its visual radius and (with a little float slack)
inside its view cone. Offsets and squared distances are computed exactly as the oracle does
(same float64 operations in the same order), so the distances handed on are bit-identical to
the oracle's; an axis on which every entity has the same coordinate (a planar scene) is
skipped, which changes nothing because its offsets are exactly zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class NearPairs:
    """Surviving candidates: index into the candidate list, squared distance, forward·offset."""

    hit: np.ndarray
    d2: np.ndarray
    along: np.ndarray


def sorted_columns(positions: np.ndarray, order: np.ndarray) -> list[np.ndarray]:
    """Entity coordinates in table order, one contiguous column per axis that varies (a
    constant z is left out: its offsets are exactly 0)."""
    z = positions[:, 2]
    planar = len(z) > 0 and z.min() == z.max()
    return [np.ascontiguousarray(positions[order, axis]) for axis in range(2 if planar else 3)]


def near_pairs(columns: list[np.ndarray], flat: np.ndarray, row: np.ndarray,
               observer_pos: np.ndarray, forward: np.ndarray, cone_cos: np.ndarray,
               sphere: np.ndarray, visual: np.ndarray, self_at: np.ndarray) -> NearPairs:
    """Cut candidates at table positions ``flat`` of observer rows ``row``.

    ``columns`` come from :func:`sorted_columns`; ``observer_pos``, ``forward``, ``cone_cos``
    (float64), ``sphere`` and ``visual`` (radii) and ``self_at`` (the observer's own position
    in the table order) are per observer row.
    """
    # few buffers of the candidates' length, reused through ``out=``: this loop touches
    # ~40k candidates per tick, and fresh temporaries cost page faults and cache misses
    k = len(flat)
    delta, scratch = np.empty(k), np.empty(k)
    d2, along = np.empty(k), np.zeros(k)
    for axis, column in enumerate(columns):
        np.take(column, flat, out=delta)
        delta -= np.take(np.ascontiguousarray(observer_pos[:, axis]), row, out=scratch)
        np.take(np.ascontiguousarray(forward[:, axis]), row, out=scratch)
        scratch *= delta
        along += scratch  # 0 + x·fx is exactly x·fx: same rounding as the oracle's sum
        if axis == 0:
            np.multiply(delta, delta, out=d2)
        else:
            delta *= delta
            d2 += delta
    d = np.sqrt(d2, out=delta)
    slack = 1e-6 * (1.0 + float(visual.max(initial=0.0)))
    bound = np.take(cone_cos, row, out=scratch)
    bound *= d
    bound -= slack
    near = np.greater_equal(along, bound)
    test = np.empty(k, bool)
    near &= np.greater(np.take(visual * visual, row, out=scratch), d2, out=test)
    near |= np.greater(np.take(sphere * sphere, row, out=scratch), d2, out=test)
    near &= np.not_equal(flat, np.take(self_at, row), out=test)  # nobody is its own candidate
    hit = np.flatnonzero(near)
    return NearPairs(hit, d2[hit], along[hit])

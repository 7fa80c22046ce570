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


def near_pairs(positions: np.ndarray, order: np.ndarray, flat: np.ndarray, row: np.ndarray,
               observer_pos: np.ndarray, forward: np.ndarray, cone_cos: np.ndarray,
               sphere: np.ndarray, visual: np.ndarray, self_at: np.ndarray) -> NearPairs:
    """Cut candidates ``order[flat]`` of observer rows ``row``.

    ``observer_pos``, ``forward``, ``cone_cos`` (float64), ``sphere`` and ``visual`` (radii)
    and ``self_at`` (the observer's own position in ``order``) are per observer row.
    """
    def offset(axis: int) -> np.ndarray:
        delta = np.ascontiguousarray(positions[:, axis])[order][flat]
        delta -= observer_pos[:, axis][row]
        return delta

    dx = offset(0)
    d2 = dx * dx
    along = dx * np.ascontiguousarray(forward[:, 0])[row]
    z = positions[:, 2]
    planar = len(z) > 0 and z.min() == z.max()  # then z offsets are exactly 0
    for axis in (1,) if planar else (1, 2):
        delta = offset(axis)
        along += delta * np.ascontiguousarray(forward[:, axis])[row]
        delta *= delta
        d2 += delta
    d = np.sqrt(d2)
    slack = 1e-6 * (1.0 + float(visual.max(initial=0.0)))
    bound = cone_cos[row]
    bound *= d
    bound -= slack
    near = along >= bound
    near &= (visual * visual)[row] > d2
    near |= (sphere * sphere)[row] > d2
    near &= flat != self_at[row]  # nobody is a candidate of itself
    hit = np.flatnonzero(near)
    return NearPairs(hit, d2[hit], along[hit])

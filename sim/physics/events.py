"""Collision events: pairs that started touching this step with a noticeable impulse.

The server turns each event into a DIS Collision PDU, so one event per body pair (not per
contact point): location and relative velocity are impulse-weighted over the pair's points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dve.sim.physics.contacts import Contacts


@dataclass
class CollisionEvents:
    """Struct-of-arrays of begin-touch events (entity ids, not rows)."""

    id_a: np.ndarray
    id_b: np.ndarray
    location: np.ndarray  # (k, 3) world
    normal: np.ndarray  # (k, 3) from a to b
    relative_velocity: np.ndarray  # (k, 3) of b relative to a before the impact
    impulse: np.ndarray  # (k,) total normal impulse, N s

    def __len__(self) -> int:
        return self.id_a.shape[0]

    @staticmethod
    def empty() -> CollisionEvents:
        z = np.zeros(0, np.int64)
        return CollisionEvents(z, z.copy(), np.zeros((0, 3)), np.zeros((0, 3)),
                               np.zeros((0, 3)), np.zeros(0))


def touching_pairs(pair: np.ndarray, impulse: np.ndarray) -> np.ndarray:
    """Sorted unique pair keys that carried a positive normal impulse."""
    return np.unique(pair[impulse > 0.0])


def begin_touch_events(contacts: Contacts, pair: np.ndarray, impulse: np.ndarray,
                       rel_velocity: np.ndarray, previous: np.ndarray, ids: np.ndarray,
                       threshold: float) -> CollisionEvents:
    """Events for pairs touching now but not in ``previous`` with impulse >= threshold."""
    hit = impulse > 0.0
    fresh = hit & ~np.isin(pair, previous)
    if not np.any(fresh):
        return CollisionEvents.empty()
    sel = np.nonzero(fresh)[0]
    keys, group = np.unique(pair[sel], return_inverse=True)
    w = impulse[sel]
    total = np.bincount(group, w)

    def weighted(x: np.ndarray) -> np.ndarray:
        return np.stack([np.bincount(group, w * x[sel, k]) for k in range(3)], axis=1) / \
            total[:, None]

    first = np.zeros(keys.shape[0], dtype=np.int64)
    first[group[::-1]] = sel[::-1]
    normal = weighted(contacts.normal)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    keep = total >= threshold
    return CollisionEvents(ids[contacts.a[first]][keep], ids[contacts.b[first]][keep],
                           weighted(contacts.point)[keep], normal[keep],
                           weighted(rel_velocity)[keep], total[keep])
